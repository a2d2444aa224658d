"""The motor bus: several python-can buses, each joint's actuator on its bus under its CAN id.

Frames are standard 11-bit (python-can defaults to extended ids: every Message here sets
is_extended_id=False). Commands go out first on every bus, then replies are collected with a
deadline, so twelve motors on four buses cost one round trip, not twelve. What arrives that is
not a reply from a configured motor is kept as an anomaly for the bridge to turn into a fault:
a malformed payload is counted and dropped, never raised.

Replies arrive on the bus's `host_id` (the firmware's CAN_MASTER) and name their motor in their
first byte. A frame on a configured motor's own id is a command (our own, looped back by
`udp_multicast`, or another host's) and is ignored; anything else is an unexpected id.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

from bus.errors import BridgeError
from hw_bridge.config import CanBusConfig, CanConfig
from hw_bridge.mit_codec import REPLY_BYTES, FrameError, unpack_reply

CAN_ERR_BUSOFF = 0x40     # socketcan error class bits, in an error frame's arbitration id
CAN_ERR_BUSERROR = 0x80
# Interfaces that set their bitrate outside python-can (socketcan: `ip link`) or have none (virtual, udp).
NO_BITRATE_ARGUMENT = ("socketcan", "virtual", "udp_multicast")
POLL_SLEEP_S = 50e-6      # between polls of buses without a file descriptor (virtual, in-process tests)
MAX_FRAMES_PER_POLL = 256  # frames taken from one bus per poll; a tick's exchange is a few per motor


def frame_bits(n_bytes: int) -> int:
    """Bits on the wire of a standard-id data frame with `n_bytes` of data, worst-case bit stuffing, with the
    3-bit interframe space: 47 + 8n + floor((34 + 8n - 1) / 4). 8 bytes: 135 bits (135 µs at 1 Mbit/s)."""
    return 47 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4


def frame_time_s(n_bytes: int, bitrate: int) -> float:
    return frame_bits(n_bytes) / bitrate


def bus_fds(buses: Mapping[str, object]) -> dict[int, str] | None:
    """File descriptor -> bus name, to wait on every bus at once with select; None if one bus has none
    (python-can's `virtual` interface), and then the caller polls."""
    fds: dict[int, str] = {}
    for name, bus in buses.items():
        try:
            fd = bus.fileno()
        except (NotImplementedError, OSError):
            fd = -1
        if fd < 0:
            return None
        fds[fd] = name
    return fds


def open_can_bus(name: str, b: CanBusConfig):
    """A python-can bus for `[can.buses.<name>]`; BridgeError names the bus, interface and channel."""
    import can

    kwargs: dict[str, object] = {"interface": b.interface, "channel": b.channel}
    if b.interface not in NO_BITRATE_ARGUMENT:
        kwargs["bitrate"] = b.bitrate
    if b.interface == "udp_multicast":
        kwargs.update(port=b.udp_port, hop_limit=b.udp_hop_limit, fd=False)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, ValueError, OSError, ImportError) as exc:
        raise BridgeError(f"[can.buses.{name}]: cannot open python-can interface {b.interface!r} channel "
                          f"{b.channel!r}: {type(exc).__name__}: {exc}") from None


@dataclass(slots=True)
class Reply:
    """A motor's reply, in its own units (rad, rad/s, N·m at its shaft); `rx_time`: when it arrived (the
    interface's receive stamp), on the host's clock."""

    p: float
    v: float
    t: float
    rx_time: float


@dataclass(slots=True)
class BusCounters:
    sent: int = 0
    replies: int = 0
    malformed: int = 0        # payloads that are not MIT replies (wrong length): counted, dropped
    unexpected: int = 0       # frames from ids this bus does not have
    error_frames: int = 0
    send_errors: int = 0
    sent_bits: int = 0        # wire bits of what was sent and received, for the bus load figure
    received_bits: int = 0


@dataclass(slots=True)
class Anomaly:
    """Something on a bus that is not a motor's reply: the bridge decides whether it is a fault."""

    bus: str
    kind: str                 # "unexpected_id", "error_frame", "bus_off", "send_error", "malformed"
    detail: str
    joint: str = ""           # the motor it concerns, where one is named


@dataclass
class MotorBus:
    """Opens the [can.buses] of a config and moves MIT frames to and from its [can.motors]."""

    config: CanConfig
    clock: Callable[[], float] = time.monotonic
    counters: dict[str, BusCounters] = field(default_factory=dict)
    replies: dict[str, list[Reply]] = field(default_factory=dict)   # per joint, since the last take_replies()
    anomalies: list[Anomaly] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.joints = tuple(self.config.motors)
        self._buses: dict[str, object] = {}
        self._by_id = {(m.bus, m.can_id): j for j, m in self.config.motors.items()}
        self._motor_ids = {b: {m.can_id for m in self.config.motors.values() if m.bus == b} for b in self.config.buses}
        self._limits = {j: self.config.limits(j) for j in self.joints}
        self.counters = {b: BusCounters() for b in self.config.buses}
        self.replies = {j: [] for j in self.joints}
        self._fds: dict[int, str] | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        for name, b in self.config.buses.items():
            try:
                self._buses[name] = open_can_bus(name, b)
            except BridgeError:
                self.close()
                raise
        self._fds = bus_fds(self._buses)

    def close(self) -> None:
        for bus in self._buses.values():
            with contextlib.suppress(Exception):  # shutting down must reach every bus
                bus.shutdown()
        self._buses.clear()

    # -- sending ---------------------------------------------------------------------------
    def send(self, frames: Mapping[str, bytes]) -> float:
        """Send each joint's frame to its motor, interleaving the buses; returns the clock after the last send."""
        import can

        by_bus: dict[str, list[tuple[str, bytes]]] = {}
        for joint, data in frames.items():
            by_bus.setdefault(self.config.motors[joint].bus, []).append((joint, data))
        queues = list(by_bus.items())
        for k in range(max((len(q) for _, q in queues), default=0)):
            for bus_name, queue in queues:
                if k >= len(queue):
                    continue
                joint, data = queue[k]
                m = self.config.motors[joint]
                msg = can.Message(arbitration_id=m.can_id, data=data, is_extended_id=False)
                c = self.counters[bus_name]
                try:
                    self._buses[bus_name].send(msg, timeout=0.001)
                    c.sent += 1
                    c.sent_bits += frame_bits(len(data))
                # python-can's interfaces raise CanError; others may raise what their socket or driver does. As
                # for receiving, it is a bus fault, and the other buses still get their frames.
                except (can.CanError, OSError, ValueError, RuntimeError) as exc:
                    c.send_errors += 1
                    self.anomalies.append(Anomaly(bus_name, "send_error", f"sending to {joint} (id {m.can_id}) "
                                                  f"failed: {type(exc).__name__}: {exc}", joint))
        return self.clock()

    # -- receiving -------------------------------------------------------------------------
    def receive(self, deadline: float, waiting: Iterable[str] = (), counts: Mapping[str, int] | None = None) -> None:
        """Take frames until `deadline` on the clock or until every joint in `waiting` has a reply (or, by `counts`,
        that many replies)."""
        wanted = dict.fromkeys(waiting, 1) if counts is None else counts
        owed = {j: n - len(self.replies[j]) for j, n in wanted.items() if n > len(self.replies[j])}
        while True:
            got = self._poll_once(owed, deadline)
            if not owed:
                return
            remaining = deadline - self.clock()
            if remaining <= 0:
                return
            if not got:
                self._wait(remaining)

    def drain(self) -> None:
        """Take whatever has arrived, without waiting (up to a bound: a bus that never goes quiet is not waited
        out here; what it sends is counted as it is taken)."""
        for _ in range(4):
            if not self._poll_once({}):
                return

    def take_replies(self) -> dict[str, list[Reply]]:
        out = self.replies
        self.replies = {j: [] for j in self.joints}
        return out

    def take_anomalies(self) -> list[Anomaly]:
        out, self.anomalies = self.anomalies, []
        return out

    def _wait(self, remaining: float) -> None:
        if self._fds:
            try:
                select.select(list(self._fds), [], [], remaining)
                return
            except (OSError, ValueError):   # a bus closed under us (udp_multicast): name it, and stop selecting
                for fd, name in self._fds.items():
                    try:
                        os.fstat(fd)
                    except OSError as exc:
                        self.counters[name].error_frames += 1
                        self.anomalies.append(Anomaly(name, "error_frame", f"its socket is gone ({exc})"))
                self._fds = None
        time.sleep(min(POLL_SLEEP_S, remaining))

    def _poll_once(self, waiting: dict[str, int], deadline: float = math.inf) -> bool:
        got = False
        for name, bus in self._buses.items():
            for _ in range(MAX_FRAMES_PER_POLL):   # a babbling node must not hold the read past its deadline
                if self.clock() > deadline:
                    break
                try:
                    msg = bus.recv(timeout=0)
                except Exception as exc:  # a bus that fails to read is a bus fault, never a crash of the loop
                    self.counters[name].error_frames += 1
                    self.anomalies.append(Anomaly(name, "error_frame", f"receive failed: {type(exc).__name__}: "
                                                  f"{exc}"))
                    break
                if msg is None:
                    break
                got = True
                joint = self._handle(name, msg)
                if joint in waiting:
                    waiting[joint] -= 1
                    if waiting[joint] <= 0:
                        del waiting[joint]
        return got

    def _handle(self, bus_name: str, msg) -> str:
        """Process one frame; returns the joint whose reply it was, or ''."""
        c = self.counters[bus_name]
        b = self.config.buses[bus_name]
        data = bytes(msg.data)
        if msg.is_error_frame:
            c.error_frames += 1
            bus_off = bool(msg.arbitration_id & CAN_ERR_BUSOFF)
            self.anomalies.append(Anomaly(bus_name, "bus_off" if bus_off else "error_frame",
                                          f"{'bus-off' if bus_off else 'bus error'} (error frame, class "
                                          f"{msg.arbitration_id:#x})"))
            return ""
        if msg.is_extended_id or msg.arbitration_id not in (b.host_id, *self._motor_ids[bus_name]):
            c.unexpected += 1
            kind = "extended" if msg.is_extended_id else "standard"
            self.anomalies.append(Anomaly(bus_name, "unexpected_id", f"a frame from unexpected {kind} id "
                                          f"{msg.arbitration_id:#x} (the motors reply on {b.host_id:#x})"))
            return ""
        if msg.arbitration_id != b.host_id:
            return ""   # a command to one of our motors (our own, looped back)
        c.received_bits += frame_bits(len(data))
        if len(data) < REPLY_BYTES:
            c.malformed += 1
            self.anomalies.append(Anomaly(bus_name, "malformed", f"a {len(data)}-byte reply (expected "
                                          f"{REPLY_BYTES}): dropped"))
            return ""
        joint = self._by_id.get((bus_name, data[0]), "")
        if not joint:
            c.unexpected += 1
            self.anomalies.append(Anomaly(bus_name, "unexpected_id", f"a reply from motor id {data[0]}, which is "
                                          f"not on this bus (its ids: {sorted(self._motor_ids[bus_name])})"))
            return ""
        try:
            _, p, v, t = unpack_reply(self._limits[joint], data)
        except FrameError as exc:  # pragma: no cover - length checked above
            c.malformed += 1
            self.anomalies.append(Anomaly(bus_name, "malformed", str(exc), joint))
            return ""
        c.replies += 1
        self.replies[joint].append(Reply(p, v, t, self._rx_time(msg)))
        return joint

    def _rx_time(self, msg) -> float:
        """When the frame arrived, on this bus's clock: the interface's receive stamp (socketcan, udp_multicast: the
        kernel's; virtual: the sender's), so that a reply the host reads late is not taken for a late reply. A
        stamp that is not a wall-clock time of the last second (some adapters count from their own start) gives
        way to the time it was read."""
        now = self.clock()
        t = msg.timestamp - (time.time() - now)   # the interfaces stamp on the wall clock
        return t if now - 1.0 <= t <= now else now
