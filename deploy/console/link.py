"""The console's side of the bus: subscriptions, the heartbeat thread, requests and the operator role.

No UI here: the textual app and the gamepad reader both drive one `ConsoleLink`, and tests drive it
directly. Thread-safe: the heartbeat thread, the UI and the gamepad reader call it concurrently.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from bus import topics
from bus.errors import ConfigError
from bus.messages import Event, Heartbeat, ModeRequest, OperatorRequest, Status, TwistCommand
from bus.transport import Transport
from deploy.console.twist import ZERO, Twist, TwistLimits, clamp, nudge, ramp

log = logging.getLogger("locokit.console")

Role = Literal["waiting", "claiming", "operator", "watcher", "unclaimed"]
# The daemon trips when the operator's heartbeat is 250 ms old: below 10 Hz one lost beat would trip it.
HEARTBEAT_HZ_RANGE = (10.0, 200.0)
STALE_STATUS_S = 0.5     # the daemon sends Status every tick (50 Hz): half a second without one is a lost link
CLAIM_RETRY_S = 1.0      # a claim the daemon has not answered is sent again this often
RECENT_EVENTS = 10


@dataclass(frozen=True, slots=True)
class LinkOptions:
    heartbeat_hz: float = 20.0
    max_accel_mps2: float = 0.5          # planar change of the sent twist, m/s per s
    max_yaw_accel_radps2: float = 1.0    # yaw-rate change of the sent twist, rad/s per s
    hold_to_run: bool = False            # a gamepad's dead-man gates twist and walk (set when one is used)

    def __post_init__(self) -> None:
        lo, hi = HEARTBEAT_HZ_RANGE
        if not lo <= self.heartbeat_hz <= hi:
            raise ConfigError(f"heartbeat_hz: expected {lo:g}..{hi:g} Hz (the daemon's timeout is 250 ms), "
                              f"got {self.heartbeat_hz}")
        for name in ("max_accel_mps2", "max_yaw_accel_radps2"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"{name}: expected > 0, got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class LinkSnapshot:
    """What the console shows, taken at one instant."""

    status: Status | None            # the newest Status, None until the first arrives
    status_age_s: float | None       # since the newest Status arrived (local clock); None: never
    role: Role
    events: tuple[Event, ...]        # the last RECENT_EVENTS, oldest first
    trip_event: Event | None         # the newest kind="trip" event
    target: Twist                    # what the operator asks for (clamped)
    sent: Twist                      # what goes out (ramped toward the target, gated by the dead-man)
    heartbeat_seq: int
    deadman_held: bool | None        # None: no hold-to-run device
    pad_note: str                    # e.g. "gamepad lost: ...", "" when fine

    @property
    def stale(self) -> bool:
        return self.status_age_s is None or self.status_age_s > STALE_STATUS_S


class ConsoleLink:
    """One console's connection to the daemon of `robot_id`, identified on the bus as `console_id`."""

    def __init__(self, transport: Transport, robot_id: str, console_id: str, limits: TwistLimits,
                 options: LinkOptions | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        if not console_id:
            raise ConfigError("console id: expected a non-empty name, got ''")
        self.transport = transport
        self.robot_id = robot_id
        self.console_id = console_id
        self.limits = limits
        self.options = options or LinkOptions()
        self._clock = clock
        self._key = {name: topics.key(robot_id, name) for name in ("status", "events", "mode", "twist",
                                                                   "heartbeat", "operator")}
        self._lock = threading.Lock()
        self._status_inbox = None
        self._events_inbox = None
        self._status_count = 0
        self._status_at: float | None = None
        self._events: collections.deque[Event] = collections.deque(maxlen=RECENT_EVENTS)
        self._trip_event: Event | None = None
        self._want_control = True       # auto-claim at start; cleared when another console is seen in charge
        self._claim_sent_at: float | None = None
        self._target = ZERO
        self._sent = ZERO
        self._last_tick_at: float | None = None
        self._seq = 0
        self._deadman_held = False
        self._pad_note = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._opened = False
        self._closed = False

    # -- lifecycle -------------------------------------------------------------------------------------
    def open(self, start_heartbeat: bool = True) -> None:
        """Subscribe, then start the heartbeat thread (tests pass False and call `tick` themselves)."""
        if self._opened:
            return
        self._status_inbox = self.transport.subscribe(self._key["status"], Status, "latest")
        self._events_inbox = self.transport.subscribe(self._key["events"], Event, "all")
        self._opened = True
        if start_heartbeat:
            # A daemon thread, not the UI's event loop: a busy UI must not delay the heartbeat, but a
            # stopped or killed process must stop it, so the daemon damps the robot.
            self._thread = threading.Thread(target=self._heartbeat_loop, name="console-heartbeat", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Zero the twist and give up control if in charge, then stop the heartbeat. Safe to call twice."""
        if self._closed or not self._opened:
            self._closed = True
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.role == "operator":
            now = self._clock()
            # The zero twist goes first: the robot must not keep the last velocity with nobody in charge.
            self.transport.publish(self._key["twist"], TwistCommand(now, self._seq, 0.0, 0.0, 0.0, self.console_id))
            self.transport.publish(self._key["operator"], OperatorRequest(now, self._seq, "release", self.console_id))

    def __enter__(self) -> ConsoleLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def now(self) -> float:
        """The console's local clock (monotonic s), the one heartbeats and ages use."""
        return self._clock()

    @property
    def heartbeat_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- the periodic part -----------------------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.options.heartbeat_hz
        deadline = self._clock()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # a bus hiccup must not silently end the heartbeat: log and keep beating
                log.exception("console heartbeat tick failed")
            deadline += period
            now = self._clock()
            if deadline < now:  # overran (the process was stopped, the host was busy): skip, do not burst
                deadline = now
            self._stop.wait(deadline - now)

    def tick(self, now: float | None = None) -> None:
        """One heartbeat: publish it, follow the operator role, and publish the ramped twist while in charge."""
        now = self._clock() if now is None else now
        with self._lock:
            self._seq += 1
            seq = self._seq
        self.transport.publish(self._key["heartbeat"], Heartbeat(now, seq, self.console_id, seq))
        self._note_status(now)
        role = self._follow_role(now)
        with self._lock:
            dt = 0.0 if self._last_tick_at is None else now - self._last_tick_at
            # Capped: after a pause the ramp continues from where it was, it does not jump.
            dt = min(max(dt, 0.0), 2.0 / self.options.heartbeat_hz)
            self._last_tick_at = now
            if role != "operator":
                self._target = self._sent = ZERO  # a console that regains control starts from rest
                return
            self._sent = ramp(self._sent, self._gated_target(), dt, self.options.max_accel_mps2,
                              self.options.max_yaw_accel_radps2)
            sent = self._sent
        self.transport.publish(self._key["twist"], TwistCommand(now, seq, sent.vx, sent.vy, sent.wz, self.console_id))

    def _note_status(self, now: float) -> None:
        inbox = self._status_inbox
        if inbox is None:
            return
        with self._lock:
            if inbox.received != self._status_count:
                self._status_count = inbox.received
                self._status_at = now

    def _follow_role(self, now: float) -> Role:
        status = self._latest_status()
        with self._lock:
            if status is not None and status.operator not in ("", self.console_id):
                self._want_control = False  # someone else is in charge: watch, until the operator presses o
                self._claim_sent_at = None
            if status is not None and status.operator == self.console_id:
                self._claim_sent_at = None
            send_claim = (status is not None and status.operator == "" and self._want_control
                          and (self._claim_sent_at is None or now - self._claim_sent_at >= CLAIM_RETRY_S))
            if send_claim:
                self._claim_sent_at = now
        if send_claim:
            self._publish_operator("claim", now)
        return self.role

    # -- state -----------------------------------------------------------------------------------------
    def _latest_status(self) -> Status | None:
        return self._status_inbox.latest() if self._status_inbox is not None else None

    @property
    def role(self) -> Role:
        status = self._latest_status()
        if status is None:
            return "waiting"
        if status.operator == self.console_id:
            return "operator"
        if status.operator:
            return "watcher"
        return "claiming" if self._want_control else "unclaimed"

    @property
    def status(self) -> Status | None:
        return self._latest_status()

    def _gated_target(self) -> Twist:
        if self.options.hold_to_run and not self._deadman_held:
            return ZERO
        return self._target

    def snapshot(self) -> LinkSnapshot:
        """The state to show; drains the events inbox."""
        now = self._clock()
        self._note_status(now)
        new_events = self._events_inbox.take() if self._events_inbox is not None else []
        status, role = self._latest_status(), self.role
        with self._lock:
            for event in new_events:
                self._events.append(event)
                if event.kind == "trip":
                    self._trip_event = event
            return LinkSnapshot(
                status=status, status_age_s=None if self._status_at is None else now - self._status_at,
                role=role, events=tuple(self._events), trip_event=self._trip_event,
                target=self._gated_target(), sent=self._sent, heartbeat_seq=self._seq,
                deadman_held=self._deadman_held if self.options.hold_to_run else None, pad_note=self._pad_note)

    # -- requests --------------------------------------------------------------------------------------
    def estop(self) -> None:
        """Damp now. Any console may, in any state; the daemon latches damp until a reset."""
        now = self._clock()
        # Published before anything else (no lock, no queue): this call's latency is the e-stop's.
        self.transport.publish(self._key["mode"], ModeRequest(now, self._seq, "damp", self.console_id))
        with self._lock:
            self._target = self._sent = ZERO

    def refusal(self) -> str:
        """Why this console may not command the robot now; '' when it may (it is the operator)."""
        role = self.role
        if role == "operator":
            return ""
        if role == "waiting":
            return "no Status from the daemon yet"
        if role == "watcher":
            return f"watching ({self.status.operator} is the operator): only e-stop and o (take over)"
        return "not the operator yet (claim pending)" if role == "claiming" else "not the operator: o to claim"

    def request_mode(self, mode: Literal["idle", "stand", "walk", "reset"]) -> str:
        """Ask for a mode as the operator; returns '' when sent, else why not."""
        if why := self.refusal():
            return why
        if mode == "walk" and self.options.hold_to_run and not self._deadman_held:
            return "hold the gamepad's dead-man to walk"
        self.transport.publish(self._key["mode"], ModeRequest(self._clock(), self._seq, mode, self.console_id))
        return ""

    def set_attack_armed(self, armed: bool) -> str:
        """Arm or disarm the attack as the operator; returns '' when sent, else why not."""
        if why := self.refusal():
            return why
        self._publish_operator("arm_attack" if armed else "disarm_attack", self._clock())
        return ""

    def claim(self) -> str:
        """Take control: `claim` if nobody has it, `take_over` if another console has; '' when sent, else why not."""
        role = self.role
        if role == "waiting":
            return "no Status from the daemon yet"
        if role == "operator":
            return "already the operator"
        now = self._clock()
        with self._lock:
            self._want_control = True
            self._claim_sent_at = now
        self._publish_operator("take_over" if role == "watcher" else "claim", now)
        return ""

    def _publish_operator(self, action: Literal["claim", "take_over", "release", "arm_attack", "disarm_attack"],
                          now: float) -> None:
        self.transport.publish(self._key["operator"], OperatorRequest(now, self._seq, action, self.console_id))

    # -- twist target ----------------------------------------------------------------------------------
    def nudge_target(self, dvx: float = 0.0, dvy: float = 0.0, dwz: float = 0.0) -> str:
        """Move the target by one step as the operator; returns '' when done, else why not."""
        if why := self.refusal():
            return why
        if not self.limits.enabled:
            return "twist disabled: no policy in the run config (command ranges are 0)"
        with self._lock:
            self._target = nudge(self._target, self.limits, dvx, dvy, dwz)
        return ""

    def set_target(self, twist: Twist) -> None:
        """Set the target outright (the gamepad's sticks); clamped; ignored unless in charge."""
        if self.role != "operator":
            return
        with self._lock:
            self._target = clamp(twist, self.limits)

    def zero_target(self) -> None:
        with self._lock:
            self._target = ZERO

    def set_deadman(self, held: bool) -> None:
        """The hold-to-run button's state; releasing it zeroes the twist at once (no ramp down)."""
        with self._lock:
            self._deadman_held = held
            if not held:
                self._target = self._sent = ZERO

    def set_pad_note(self, note: str) -> None:
        with self._lock:
            self._pad_note = note
