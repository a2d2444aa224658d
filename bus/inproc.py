"""In-process transport: synchronous delivery inside one process, for lockstep runs.

Payloads go through the same encode/decode as on Zenoh, so a lockstep run exercises the
wire contract; a key nobody listens to is not encoded at all.
"""

from __future__ import annotations

from typing import TypeVar

from bus.codec import encode
from bus.transport import Inbox, Keep, RawCallback, check_payload

M = TypeVar("M")


def _under(bus_key: str, prefix: str) -> bool:
    """Zenoh's `prefix/**`: the prefix itself or anything below it."""
    return bus_key == prefix or bus_key.startswith(prefix + "/")


class InProcessTransport:
    """Transport whose publish delivers to this process's subscribers before returning."""

    def __init__(self) -> None:
        self._inboxes: dict[str, list[Inbox]] = {}
        self._taps: list[tuple[str, RawCallback]] = []
        # Who receives each key, worked out once: a logged lockstep tick publishes ~7 keys, and matching
        # them against the taps on every publish cost it ~10 µs.
        self._routes: dict[str, tuple[tuple[Inbox, ...], tuple[RawCallback, ...]]] = {}
        self._closed = False

    def _route(self, bus_key: str) -> tuple[tuple[Inbox, ...], tuple[RawCallback, ...]]:
        route = self._routes.get(bus_key)
        if route is None:
            route = self._routes[bus_key] = (
                tuple(self._inboxes.get(bus_key, ())),
                tuple(callback for prefix, callback in self._taps if _under(bus_key, prefix)))
        return route

    def publish(self, bus_key: str, msg: object) -> None:
        inboxes, taps = self._route(bus_key)
        if inboxes or taps:
            self._deliver(bus_key, encode(msg), inboxes, taps)

    def publish_payload(self, bus_key: str, payload: bytes) -> None:
        self._deliver(bus_key, check_payload(bus_key, payload), *self._route(bus_key))

    def _deliver(self, bus_key: str, payload: bytes, inboxes: tuple[Inbox, ...],
                 taps: tuple[RawCallback, ...]) -> None:
        if self._closed:
            return
        for inbox in inboxes:
            inbox.deliver(payload)
        for callback in taps:
            callback(bus_key, payload)

    def subscribe(self, bus_key: str, msg_type: type[M], keep: Keep = "latest") -> Inbox[M]:
        inbox: Inbox[M] = Inbox(bus_key, msg_type, keep)
        self._inboxes.setdefault(bus_key, []).append(inbox)
        self._routes.clear()
        return inbox

    def tap(self, key_prefix: str, callback: RawCallback) -> None:
        self._taps.append((key_prefix.rstrip("/"), callback))
        self._routes.clear()

    def close(self) -> None:
        self._closed = True
        self._inboxes.clear()
        self._taps.clear()
        self._routes.clear()

    def __enter__(self) -> InProcessTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
