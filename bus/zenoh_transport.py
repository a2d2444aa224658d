"""Zenoh transport: the bus between processes (daemon, sim, console, recorder).

Sessions find each other only through the endpoints their config names (multicast scouting is
off unless asked for), so a run talks to exactly the processes its files describe. Payloads are
the same JSON as in-process; decoding happens in the subscriber's Inbox, on Zenoh's thread.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading
import warnings
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import zenoh

from bus.codec import encode
from bus.errors import TransportError
from bus.transport import Inbox, Keep, RawCallback, check_payload

M = TypeVar("M")
log = logging.getLogger("locokit.bus")

# E-stop (mode) and the operator heartbeat must never queue behind sensor traffic: they get their
# own priority pipeline and skip batching. They also block rather than drop: on a fresh link the
# express real-time queue (2 slots) dropped 2 of 4 back-to-back puts in ~2 % of trials, and a
# dropped damp request is not acceptable; these keys are low-rate and sent by the console, not the tick.
URGENT_SUFFIXES = ("/heartbeat", "/mode", "/operator")
# The joint command is sent the moment it is put (no batching) at interactive priority, but drops
# rather than blocks: the tick must never wait on the link, and the next tick sends a newer command.
COMMAND_SUFFIXES = ("/joint_command",)
# A peer retries a missing connect endpoint forever in the background, backing off to this
# period: a sim started after the daemon is reached within about a second of coming up.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
# A client is useless without its router, so open() waits this long for it and then fails.
CLIENT_CONNECT_TIMEOUT_MS = 1000
# How long a peer's open() waits for its connect endpoints to answer (it returns as soon as they
# have, ~5 ms on loopback); without it the first publications go out before any route exists.
PEER_OPEN_WAIT_MS = 500
# Keep-alives go out every lease/4; shorter than this and a busy core drops a healthy link.
MIN_LEASE_MS = 100

_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT = re.compile(r"([a-z][a-z0-9-]*)/([^#?]+)")
_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")


def _check_endpoints(field_name: str, endpoints: tuple[str, ...], min_port: int) -> None:
    for i, endpoint in enumerate(endpoints):
        where = f"{field_name}[{i}]"
        match = _ENDPOINT.fullmatch(endpoint.split("#")[0].split("?")[0]) if isinstance(endpoint, str) else None
        if match is None:
            raise ValueError(f"{where}: expected an endpoint '<proto>/<address>' like 'tcp/127.0.0.1:7447', "
                             f"got {endpoint!r}")
        proto, address = match.groups()
        if proto in _IP_PROTOCOLS:
            host, colon, port = address.rpartition(":")
            if not (colon and host and port.isdigit() and min_port <= int(port) <= 65535):
                raise ValueError(f"{where}: expected '{proto}/<host>:<port>' with port {min_port}..65535, "
                                 f"got {endpoint!r}")


@dataclass(frozen=True, slots=True)
class ZenohConfig:
    """One process's Zenoh session (`[bus.daemon]`, `[bus.sim]` in a run config).

    Peers do not forward for each other: two peers that both only connect to a third reach each
    other only if one of them listens (`tcp/127.0.0.1:0` will do), so gossip can introduce them.
    """

    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ()        # e.g. ("tcp/127.0.0.1:7447",); port 0 picks a free one
    connect: tuple[str, ...] = ()       # endpoints of peers (or, for a client, its router)
    multicast_scouting: bool = False    # off unless configured: only explicit endpoints
    gossip_scouting: bool = True        # peers learn each other through the ones they connect to
    lease_ms: int | None = None         # transport/link/tx/lease; Zenoh's 10 s if unset

    def __post_init__(self) -> None:
        _check_endpoints("listen", self.listen, min_port=0)
        _check_endpoints("connect", self.connect, min_port=1)
        if self.mode == "client" and self.listen:
            raise ValueError(f"listen: a client does not listen (it reaches peers through its router), "
                             f"got {list(self.listen)}; use mode = \"peer\" to listen")
        if not (self.connect or self.multicast_scouting) and (self.mode == "client" or not self.listen):
            needs = "connect" if self.mode == "client" else "listen or connect"
            raise ValueError(f"a {self.mode} with no {needs} endpoints and multicast_scouting off could never "
                             f"find anyone; set {needs} (e.g. \"tcp/127.0.0.1:7447\") or multicast_scouting = true")
        if self.lease_ms is not None and self.lease_ms < MIN_LEASE_MS:
            raise ValueError(f"lease_ms: expected >= {MIN_LEASE_MS} ms (keep-alives go every lease/4), "
                             f"got {self.lease_ms}")


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """The Zenoh session config for `cfg`; every value that shapes discovery is written out."""
    client = cfg.mode == "client"
    entries: dict[str, Any] = {
        "mode": cfg.mode,
        # Written even when empty: Zenoh's default peer listens on every interface.
        "listen/endpoints": list(cfg.listen),
        "connect/endpoints": list(cfg.connect),
        "connect/timeout_ms": CLIENT_CONNECT_TIMEOUT_MS if client else -1,
        "connect/exit_on_failure": client,
        "connect/retry": CONNECT_RETRY,
        "scouting/delay": PEER_OPEN_WAIT_MS,
        "scouting/timeout": CLIENT_CONNECT_TIMEOUT_MS,  # a client scouting for its router by multicast
        "open/return_conditions/connect_scouted": True,
        "open/return_conditions/declares": True,
        "scouting/multicast/enabled": cfg.multicast_scouting,
        "scouting/gossip/enabled": cfg.gossip_scouting,
    }
    if cfg.lease_ms is not None:
        entries["transport/link/tx/lease"] = cfg.lease_ms
    conf = zenoh.Config()
    for key, value in entries.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _zenoh_message(exc: Exception) -> str:
    return _RUST_LOCATION.sub("", str(exc)).strip()


# Publishers kept per key: each is declared once and reused, but a sender of ever new keys must not grow the cache
# (and every later declaration's cost) without bound.
MAX_PUBLISHERS = 1024
MAX_KEY_CHARS = 1024   # a key much longer made Zenoh's Rust side panic (a BaseException no caller catches)

class ZenohTransport:
    """Transport over one Zenoh session; the interface of `bus.transport.Transport`.

    Callbacks (Inbox delivery, taps) run on Zenoh's threads, also for this session's own
    publications: the recorder can tap the daemon's session.
    """

    def __init__(self, config: ZenohConfig) -> None:
        self._closed = True  # until the session exists, so __del__ has nothing to warn about
        self.config = config
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self._tap_failures = 0
        try:
            self._session = zenoh.open(zenoh_config(config))
        except zenoh.ZError as exc:
            raise TransportError(f"zenoh {config.mode} session (listen {list(config.listen)}, connect "
                                 f"{list(config.connect)}) could not open: {_zenoh_message(exc)}") from None
        self._closed = False

    def publish(self, bus_key: str, msg: object) -> None:
        self.publish_payload(bus_key, encode(msg))

    def publish_payload(self, bus_key: str, payload: bytes) -> None:
        """Send bytes on `bus_key`; after close() this does nothing, like the in-process transport."""
        if self._closed:
            return
        payload = check_payload(bus_key, payload)
        publisher = self._publishers.get(bus_key) or self._declare_publisher(bus_key)
        if publisher is None:  # closed by another thread meanwhile
            return
        try:
            publisher.put(payload)
        except zenoh.ZError as exc:
            if self._closed:  # closed by another thread between the check and the put
                return
            raise TransportError(f"publish on {bus_key!r}: {_zenoh_message(exc)}") from None

    def subscribe(self, bus_key: str, msg_type: type[M], keep: Keep = "latest") -> Inbox[M]:
        # Decoded on Zenoh's thread as it arrives, so the tick finds the frame ready: measured, this beats
        # pulling the newest sample from a ring and decoding it in the tick (0.8 against 1.3 ms p50).
        inbox: Inbox[M] = Inbox(bus_key, msg_type, keep)
        self._declare_subscriber(bus_key, lambda sample: inbox.deliver(sample.payload.to_bytes()))
        return inbox

    def tap(self, key_prefix: str, callback: RawCallback) -> None:
        """Call `callback(key, payload)` for every sample under `key_prefix/**` (Zenoh's `**` also matches
        `key_prefix` itself). An exception from the callback is logged, never raised into Zenoh."""
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                callback(key, sample.payload.to_bytes())
            except Exception:
                self._tap_failures += 1
                if self._tap_failures <= 10 or self._tap_failures % 1000 == 0:  # throttled, like Inbox
                    log.exception("tap %s failed on %s (failure #%d)", key_prefix, key, self._tap_failures)

        self._declare_subscriber(key_prefix.rstrip("/") + "/**", on_sample)

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._publishers.clear()
        self._subscribers.clear()
        try:
            self._session.close()
        except zenoh.ZError as exc:  # nothing left to release; the process is shutting this down
            log.warning("closing the zenoh session: %s", _zenoh_message(exc))

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if not getattr(self, "_closed", True):
            warnings.warn("ZenohTransport was not closed; call close() or use it as a context manager",
                          ResourceWarning, stacklevel=2)

    def _declare_publisher(self, bus_key: str) -> zenoh.Publisher | None:
        # A key Zenoh would fan out (a wildcard) or cannot take (a lone surrogate; one so long that its Rust side
        # panics, a BaseException no caller catches) is refused here, naming it.
        try:
            bus_key.encode()
        except UnicodeEncodeError:
            raise TransportError(f"publish on {bus_key!r}: the key is not valid UTF-8") from None
        if len(bus_key) > MAX_KEY_CHARS or any(c in bus_key for c in "*$?#"):
            raise TransportError(f"publish on {bus_key[:80]!r}: expected a key without wildcards (* $ ? #) and "
                                 f"at most {MAX_KEY_CHARS} characters, got {len(bus_key)}")
        urgent = bus_key.endswith(URGENT_SUFFIXES)
        command = bus_key.endswith(COMMAND_SUFFIXES)
        priority = zenoh.Priority.REAL_TIME if urgent else (
            zenoh.Priority.INTERACTIVE_HIGH if command else zenoh.Priority.DATA)
        with self._lock:
            if self._closed:
                return None
            publisher = self._publishers.get(bus_key)
            if publisher is None:
                try:
                    publisher = self._session.declare_publisher(
                        bus_key,
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK if urgent else zenoh.CongestionControl.DROP,
                        priority=priority,
                        express=urgent or command,
                    )
                except zenoh.ZError as exc:
                    raise TransportError(f"publisher for {bus_key!r}: {_zenoh_message(exc)}") from None
                if len(self._publishers) >= MAX_PUBLISHERS:   # keys without end (a sender's bug): the oldest goes
                    old_key = next(iter(self._publishers))
                    with contextlib.suppress(zenoh.ZError):
                        self._publishers.pop(old_key).undeclare()
                self._publishers[bus_key] = publisher
        return publisher

    def _declare_subscriber(self, key_expr: str, handler: Any) -> zenoh.Subscriber:
        with self._lock:
            if self._closed:
                raise TransportError(f"subscribe to {key_expr!r}: the transport is closed")
            try:
                # Zenoh undeclares a subscriber when its object is dropped: keep it until close().
                subscriber = self._session.declare_subscriber(key_expr, handler)
                self._subscribers.append(subscriber)
            except zenoh.ZError as exc:
                raise TransportError(f"subscriber for {key_expr!r}: {_zenoh_message(exc)}") from None
        return subscriber
