"""The transport seam: publish and subscribe messages by bus key, one interface for all.

A subscription decodes every payload as the topic's message type; a payload that does not
decode is counted and dropped with its reason logged, never raised into the caller.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from typing import Generic, Literal, Protocol, TypeVar

from bus.codec import decode
from bus.errors import DecodeError, TransportError

M = TypeVar("M")
Keep = Literal["latest", "all"]
RawCallback = Callable[[str, bytes], None]
log = logging.getLogger("locokit.bus")

# An "all" inbox that nobody drains must not grow without bound: past this it drops the oldest.
ALL_QUEUE_LIMIT = 10_000


def check_payload(bus_key: str, payload: object) -> bytes:
    """A payload as the transports send it: bytes (a str would break a recorder's batch, and Zenoh took it)."""
    if not isinstance(payload, (bytes, bytearray)):
        raise TransportError(f"publish on {bus_key!r}: expected a bytes payload, got {type(payload).__name__}")
    return bytes(payload)


class Inbox(Generic[M]):
    """What arrived on one key. Thread-safe: Zenoh delivers on its own threads.

    keep="latest": `latest()` is the newest message (commands, heartbeats, sensor frames).
    keep="all": `take()` returns every message since the last call (events, mode requests).
    """

    def __init__(self, bus_key: str, msg_type: type[M], keep: Keep) -> None:
        if keep not in ("latest", "all"):
            raise ValueError(f"keep: expected 'latest' or 'all', got {keep!r}")
        self.key = bus_key
        self.msg_type = msg_type
        self.keep = keep
        self.received = 0
        self.malformed = 0
        self.overflowed = 0
        self.last_error = ""
        # Called with each decoded message on the delivering thread, after it is stored: for what cannot
        # wait for the next tick (an e-stop wakes the daemon; a heartbeat is stamped as it arrives).
        self.listener: Callable[[M], None] | None = None
        self._lock = threading.Lock()
        self._queue: collections.deque[M] = collections.deque(maxlen=1 if keep == "latest" else ALL_QUEUE_LIMIT)

    def deliver(self, payload: bytes) -> None:
        """Decode and store one payload; a bad payload is counted and dropped."""
        try:
            msg = decode(self.msg_type, payload)
        except DecodeError as exc:
            with self._lock:
                self.malformed += 1
                self.last_error = str(exc)
                count = self.malformed
            if count <= 10 or count % 1000 == 0:  # throttled: a flood must not stall the loop
                log.warning("dropped malformed payload #%d on %s: %s", count, self.key, exc)
            return
        with self._lock:
            if self.keep == "all" and len(self._queue) == self._queue.maxlen:
                self.overflowed += 1
            self._queue.append(msg)
            self.received += 1
        if self.listener is not None:
            try:
                self.listener(msg)
            except Exception:  # the sender's thread (Zenoh's, or a publisher in process) must not see it
                log.exception("listener on %s failed", self.key)

    def latest(self) -> M | None:
        """The newest message received, or None if none yet (it stays until replaced)."""
        with self._lock:
            return self._queue[-1] if self._queue else None

    def take(self) -> list[M]:
        """Every message since the last take, oldest first."""
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
            return out


class Transport(Protocol):
    """Moves messages by bus key (`locokit/<robot_id>/<topic>`)."""

    def publish(self, bus_key: str, msg: object) -> None:
        """Encode and send one message; never blocks the tick for long."""

    def publish_payload(self, bus_key: str, payload: bytes) -> None:
        """Send an already-encoded payload (replay, recorder tests)."""

    def subscribe(self, bus_key: str, msg_type: type[M], keep: Keep = "latest") -> Inbox[M]:
        """Start receiving a key into an Inbox."""

    def tap(self, key_prefix: str, callback: RawCallback) -> None:
        """Call `callback(key, payload)` for every payload under `key_prefix/**` (recording)."""

    def close(self) -> None:
        """Release the session; safe to call twice."""
