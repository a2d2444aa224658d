"""The robot-side daemon: one tick read -> estimate -> observe -> act -> check -> write -> log.

The daemon sees only the seams (bridge, clock, transport, policy); `deploy.stack` builds the
combination. Any exception inside a tick latches damp with its cause: no fault may leave
the last command standing.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from attacker.envelope import AttackVector, Envelope
from attacker.observation import observation_from_bus
from attacker.spaces import with_orientation_error
from bus import topics
from bus.errors import BridgeError, ConfigError, LocokitError
from bus.joint_order import JointOrder
from bus.messages import (
    AttackFrame,
    Event,
    GroundTruth,
    Heartbeat,
    JointCommand,
    ModeRequest,
    OperatorRequest,
    Perturbation,
    SensorFrame,
    StateEstimate,
    Status,
    TickRecord,
    TwistCommand,
)
from bus.quaternion import tilt_rad
from deploy.clock import Clock
from deploy.config import SIM_BRIDGES, RunConfig
from deploy.modes import ModeMachine
from deploy.observation import ObservationBuilder
from deploy.operator import OperatorGate
from deploy.run_stats import RunStats
from deploy.watchdog import Trip, Watchdog
from estimator.truth import estimate_from_truth

if TYPE_CHECKING:
    from deploy.policy import Policy

log = logging.getLogger("locokit.daemon")
SETTLE_S = 1.0  # after the stand ramp, before the standing height counts
# The policy inputs an experiment may take from the simulator's truth (Stack.policy_truth): the estimate's fields
POLICY_TRUTH_FIELDS = {"lin_vel": ("base_lin_vel_body", "base_lin_vel_world"), "ang_vel": ("base_ang_vel_body",),
                       "orientation": ("base_quat",)}
# A bridge polled ahead of the tick takes its replies until this long before the tick, so the tick starts on time.
PREFETCH_MARGIN_S = 0.0005


@dataclass(frozen=True, slots=True)
class Sensed:
    """A tick's sensing: the bridge's frame (None: no frame, so damp), its joint positions and velocities in robot
    order, the simulator's ground truth (if any) and the estimate."""

    frame: SensorFrame | None
    q: np.ndarray | None = None
    dq: np.ndarray | None = None
    truth: GroundTruth | None = None
    estimate: StateEstimate | None = None


@dataclass
class Stack:
    """The combination a run uses; `truth` is the ground-truth source (sim only) or None."""

    bridge: Any
    clock: Clock
    transport: Any
    truth: Any | None
    policy: Policy | None
    estimator: Any | None          # estimator.leg_odometry.LegOdometryEstimator; None: the estimate is the truth
    publish_inputs: bool          # the bridge is in this process: put its frames on the bus
    lockstep: bool
    closers: list = field(default_factory=list)
    monitor: Any = None           # where state, status, events go (deploy.rt_publisher): inline or threaded
    watchdog: Watchdog | None = None  # None: --watchdog off (sim comparison runs only)
    record_ticks: bool = False    # publish a TickRecord every tick (a logged run)
    attack_source: Any = None     # attacker.sources.AttackSource run inside the daemon (--attack), or None: the bus
    attack_start_s: float | None = None  # when the daemon arms its own attack source
    # The daemon's own attack source observes the simulator's ground truth rather than the estimate the policy
    # walks on (a sim-only experiment: is an adversary's loss on the estimate its own observation or the policy's?)
    attack_sees_truth: bool = False
    # The same for the policy, input by input: these of its estimated inputs (POLICY_TRUTH_FIELDS) replaced by the
    # simulator's truth; the rest of the daemon (watchdog, log, the attack) keeps the estimate
    policy_truth: tuple[str, ...] = ()
    seed: int = 0                 # the run's seed: the sim's noise, and the daemon's own attack source
    # Trials with the watchdog off (the robot may fall) evaluate its motion rules here too, acting on nothing:
    # the first would-be trip while walking is kept in `Daemon.shadow_trip`.
    shadow_watchdog: Watchdog | None = None

    def close(self) -> None:
        for close in reversed(self.closers):
            try:
                close()
            except Exception:  # closing must reach every part even if one fails
                log.exception("error while closing %s", close)


# Past this many refused requests in one tick, the rest are counted in one event instead of one each.
REFUSED_EVENTS_PER_TICK = 10


class Daemon:
    """Runs the tick loop on a stack until a duration has elapsed on its clock."""

    def __init__(self, cfg: RunConfig, stack: Stack, *, target_mode: str = "stand",
                 twist: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        if target_mode not in ("idle", "stand", "walk"):
            raise ValueError(f"target_mode: expected idle, stand or walk, got {target_mode!r}")
        self.cfg = cfg
        self.stack = stack
        self.robot = cfg.robot
        self.period = cfg.daemon.control_period_s
        self.joint_names = cfg.robot.joint_names
        self.default_q = np.array([cfg.robot.default_joint_angles[j] for j in self.joint_names])
        self.target_mode = target_mode
        self.modes = ModeMachine()
        self.tick_count = 0
        self.twist = np.array(twist, dtype=np.float64)
        self.stats = RunStats(self.period)
        self.trip_rule = ""
        self.watchdog = stack.watchdog
        self.gate = OperatorGate()
        self.attack_armed = False
        self.refused_twists = 0        # twists from a console that is not the operator
        self._stand_from: np.ndarray | None = None
        self._stand_t0 = 0.0
        self._startup_walk = target_mode == "walk"  # once: stand, then walk when the ramp is done
        self._last_frame: SensorFrame | None = None
        self._sensed: Sensed | BaseException | None = None   # sensed ahead of the next tick, or how that failed
        self._last_estimate = None
        self._empty = np.zeros(0)
        self._tick_io = (np.zeros(3), self._empty, self._empty)   # command, observation, action of this tick
        self._next_deadline: float | None = None
        self._frame_order = JointOrder(self.joint_names)
        self._key = {name: topics.key(cfg.robot_id, name) for name in topics.TOPICS}
        tr = stack.transport
        self._monitor = stack.monitor
        self._twist_inbox = tr.subscribe(self._key["twist"], TwistCommand, "all")
        self._mode_inbox = tr.subscribe(self._key["mode"], ModeRequest, "all")
        self._operator_inbox = tr.subscribe(self._key["operator"], OperatorRequest, "all")
        # An e-stop does not wait for the next tick: its arrival wakes the loop (real time), which damps at once.
        self._wake = threading.Event()
        # ...and is latched here too: a flood of requests that overflows the inbox drops its oldest, and the
        # e-stop must not be among what is lost.
        self._estop: ModeRequest | None = None
        self._refused = (-1, 0)   # (tick, refused events in it)
        self._mode_inbox.listener = self._on_mode_request
        # Heartbeats are stamped on our clock as they arrive, so their age is not rounded up to a tick.
        self._heartbeat_inbox = tr.subscribe(self._key["heartbeat"], Heartbeat, "latest")
        self._heartbeat_inbox.listener = lambda hb: self.gate.heard(hb.source, stack.clock.now(), hb.seq)
        # Only an in-process bridge that can push bodies takes perturbations from the daemon; `locokit sim`
        # subscribes to them itself, and a hardware bridge has no way to apply them.
        self._apply_wrench = getattr(stack.bridge, "apply_wrench", None) if stack.publish_inputs else None
        self._perturbation_inbox = tr.subscribe(self._key["perturbation"], Perturbation, "all")
        self._attack_inbox = tr.subscribe(self._key["attack"], AttackFrame, "latest")
        self._inboxes = {"twist": self._twist_inbox, "mode": self._mode_inbox, "operator": self._operator_inbox,
                         "heartbeat": self._heartbeat_inbox, "perturbation": self._perturbation_inbox,
                         "attack": self._attack_inbox}
        self._attack_heard = -math.inf
        self._attack_inbox.listener = lambda _: setattr(self, "_attack_heard", stack.clock.now())
        # Forces: an in-process sim bridge takes them here; `locokit sim` applies what `attack/applied` says;
        # a hardware bridge cannot, so the perturbation space is closed for it.
        self._attack_forces = getattr(stack.bridge, "set_attack_forces", None) if stack.publish_inputs else None
        remote_sim = not stack.publish_inputs and cfg.bridge.kind in SIM_BRIDGES
        spaces = ("command", "observation") + (("perturbation",) if self._attack_forces or remote_sim else ())
        self.envelope = Envelope(cfg.robot.attack, len(cfg.robot.foot_names), spaces)
        self.attack = AttackVector(foot_forces=np.zeros((len(cfg.robot.foot_names), 3)))  # applied this tick
        self._attack_proposed = np.zeros(0)
        self._attack_armed_at: float | None = None
        self.shadow_trip: tuple[float, Trip] | None = None
        self.policy = stack.policy
        if self.policy is not None:
            c = self.policy.contract
            self.obs = ObservationBuilder(c, self.joint_names)
            index = {j: i for i, j in enumerate(c.joint_names)}
            order = [index[j] for j in self.joint_names]
            self.policy_kp, self.policy_kd = c.kp[order], c.kd[order]
            self.command_low = np.array([c.command_ranges[k][0] for k in ("lin_vel_x", "lin_vel_y", "ang_vel_z")])
            self.command_high = np.array([c.command_ranges[k][1] for k in ("lin_vel_x", "lin_vel_y", "ang_vel_z")])
        if target_mode == "walk" and self.policy is None:
            raise ConfigError("--mode walk needs a policy: give --policy or set [daemon] policy")

    @property
    def mode(self) -> str:
        return self.modes.mode

    def malformed_messages(self) -> dict[str, int]:
        """Per input topic, the payloads the daemon's inbox could not decode or refused (a NaN twist), and dropped."""
        return {topic: inbox.malformed for topic, inbox in self._inboxes.items()}

    def overflowed_messages(self) -> dict[str, int]:
        """Per input topic kept in full (twist, mode, operator, perturbation), the messages dropped, oldest first,
        because more arrived between two ticks than the inbox holds (bus.transport.ALL_QUEUE_LIMIT)."""
        return {topic: inbox.overflowed for topic, inbox in self._inboxes.items() if inbox.keep == "all"}

    def _on_mode_request(self, req: ModeRequest) -> None:   # on the delivering thread
        if req.mode == "damp":
            self._estop = req
            self._wake.set()

    # -- the loop --------------------------------------------------------------------------
    def run(self, duration_s: float) -> dict[str, Any]:
        clock = self.stack.clock
        n_ticks = round(duration_s / self.period)
        wall0 = time.perf_counter()
        # A later run() continues on the period grid: its first tick is one period after the last one,
        # not a second tick at the same instant (or, on the wall clock, now if that is later).
        t0 = clock.now() if self._next_deadline is None else max(self._next_deadline, clock.now())
        # The first run() asks for the target mode (a later one continues); the daemon starts in idle already.
        if self.tick_count == 0 and self.target_mode != "idle":
            first = "stand" if self.target_mode == "walk" else self.target_mode
            self._request(first, f"startup (--mode {self.target_mode})")
        # A bridge that polls its motors (the CAN bridge) may be asked ahead of the tick, so that the tick finds
        # the state in rather than waiting out the bus's round trip (real time only: lockstep has no bus). The
        # state is then estimated at once, so the tick itself only decides and sends.
        prefetch = getattr(self.stack.bridge, "prefetch", None)
        lead = 0.0 if self.stack.lockstep or prefetch is None else getattr(self.stack.bridge, "poll_lead_s", 0.0)
        at_tick = getattr(self.stack.bridge, "at_tick", None)
        k = 0
        while k < n_ticks:
            deadline = t0 + k * self.period
            try:
                if lead > 0:
                    self._wait(deadline - lead)
                    # it may take replies until shortly before the tick, not past it
                    self._prefetch(prefetch, deadline - PREFETCH_MARGIN_S - clock.now())
                    self._sense_ahead(clock.now())
                self._wait(deadline)
                started = clock.now()
                if at_tick is not None:   # the bridge times its commands from the deadline
                    at_tick(max(0.0, started - deadline))
                c0 = time.perf_counter_ns()
                self.tick(started)
            except KeyboardInterrupt:  # Ctrl-C or SIGTERM: leave the robot damped, not holding its last command
                self._sensed = None
                self._request("damp", "interrupted (Ctrl-C or SIGTERM)")
                self._publish(clock.now(), None, None, self._safe_damping(clock.now()))
                self._monitor.flush()
                self.stats.interrupted = True
                break
            compute_s = (time.perf_counter_ns() - c0) * 1e-9
            k += 1
            # A tick that ends past later deadlines skips them instead of bursting to catch up.
            behind = int((clock.now() - (t0 + k * self.period)) // self.period) + 1 if not self.stack.lockstep else 0
            missed = max(0, behind)
            if missed:
                k += missed
                log.warning("overrun: tick %d took %.1f ms, skipped %d deadline(s)",
                            self.tick_count, compute_s * 1e3, missed)
            self.stats.record_timing(started, compute_s, missed)
            if self.watchdog is not None and not self.stack.lockstep:
                self.watchdog.record_overrun(missed)
        self._next_deadline = t0 + k * self.period
        return self.stats.summary(
            ticks=self.tick_count, sim_time_s=clock.now() - t0, wall_time_s=time.perf_counter() - wall0,
        )

    def _wait(self, t: float) -> None:
        """Until `t` on the clock; an e-stop that arrives meanwhile is acted on at once."""
        clock = self.stack.clock
        while clock.wait_until(t, self._wake):
            self._wake.clear()
            self._estop_now(clock.now())

    def _prefetch(self, prefetch, wait_s: float) -> None:
        try:
            prefetch(wait_s)
        except Exception:   # read() polls again and reports what is wrong; the loop must go on
            log.exception("polling the bridge ahead of tick %d failed", self.tick_count)

    def _sense_ahead(self, t: float) -> None:
        try:
            self._sensed = self._sense(t)
        except Exception as exc:   # raised again in the tick, which damps as it would have
            self._sensed = exc

    def tick(self, t: float) -> None:
        """One control tick at time `t` on the daemon's clock: sense (unless done ahead of it), then decide and
        send."""
        sensed, self._sensed = self._sensed, None
        truth: GroundTruth | None = None
        estimate = None
        command: JointCommand | None = None
        wd = self.watchdog
        self._tick_io = (np.zeros(3), self._empty, self._empty)
        try:
            if isinstance(sensed, BaseException):
                raise sensed
            if sensed is None:
                sensed = self._sense(t)
            frame, q, dq, truth, estimate = sensed.frame, sensed.q, sensed.dq, sensed.truth, sensed.estimate
            self._operator_inputs(t)
            if wd is not None:
                self._check(wd.check_heartbeat(self.gate.heartbeat_age(t), self.gate.operator,
                                               self.gate.shared_operator_id(t)), t)
                self._check(wd.check_overruns(), t)
            self._attack_step(t, truth)
            if frame is None or self.mode == "damp":
                command = self._safe_damping(t)
            else:
                if self.stack.policy_truth and estimate is not None:
                    estimate = dataclasses.replace(estimate, **{
                        f: getattr(truth, f) for name in self.stack.policy_truth for f in POLICY_TRUTH_FIELDS[name]})
                command = self._command(t, q, dq, estimate)
                command = self.stack.bridge.write(command)
        except Exception as exc:  # any fault ends in damp, with its cause on the bus
            log.exception("tick %d failed", self.tick_count)
            rule = "bridge_fault" if isinstance(exc, BridgeError) else "exception"
            self._trip(rule, t, detail=f"{type(exc).__name__}: {exc}")
            command = self._safe_damping(t)
        self._publish(t, truth, estimate, command)
        self._monitor.flush()
        self.tick_count += 1

    def _sense(self, t: float) -> Sensed:
        """Read the bridge, check its inputs, estimate the state and check the motion (trips land here)."""
        wd = self.watchdog
        frame = self._read(t)
        if frame is None:
            return Sensed(None)
        q, dq, tau = self._joint_state(frame)
        if wd is not None:
            self._check(wd.check_inputs(t, self.tick_count, frame, q, dq), t)
        truth = self.stack.truth.ground_truth() if self.stack.truth is not None else None
        ekf = self.stack.estimator
        estimate = estimate_from_truth(truth) if ekf is None else ekf.update(frame)
        self._last_estimate = estimate
        if wd is not None and self.mode in ("stand", "walk"):
            if not estimate.healthy:
                self._trip("estimator", t, value=estimate.nis_mean, threshold=ekf.config.health.divergence_nis,
                           detail=f"estimator unhealthy: {ekf.diagnosis()}")
            ramp_done = self.mode == "walk" or t - self._stand_t0 >= self.robot.stand.ramp_s
            self._check(wd.check_motion(estimate, q, tau, joint_limits=ramp_done), t)
        shadow = self.stack.shadow_watchdog
        if shadow is not None and self.shadow_trip is None and self.mode == "walk":
            trip = shadow.check_motion(estimate, q, tau, joint_limits=True)
            if trip is not None:
                self.shadow_trip = (t, trip)
        return Sensed(frame, q, dq, truth, estimate)

    def _read(self, t: float) -> SensorFrame | None:
        try:
            frame = self.stack.bridge.read()
        except BridgeError as exc:  # no frame at all: nothing to estimate from, so damp
            self._trip("bridge_fault", t, detail=f"reading the bridge: {exc}")
            return None
        self._last_frame = frame
        return frame

    def _estop_now(self, t: float) -> None:
        """Between ticks: an e-stop arrived. Damp now rather than at the next tick (up to a period later)."""
        was = self.mode
        self._mode_requests(t)
        if self.mode == "damp" and was != "damp":
            command = self._safe_damping(t)
            if command is not None and self.stack.publish_inputs:
                self._monitor.publish(self._key["joint_command"], command)
            self._monitor.flush()

    def _check(self, trip: Trip | None, t: float) -> None:
        if trip is not None:
            self._trip(trip.rule, t, value=trip.value, threshold=trip.threshold, detail=trip.detail)

    # -- per-tick parts --------------------------------------------------------------------
    def _operator_inputs(self, t: float) -> None:
        for req in self._operator_inbox.take():
            self._operator_request(req, t)
        self._mode_requests(t)
        tick, n = self._refused
        if tick == self.tick_count and n > REFUSED_EVENTS_PER_TICK:   # the summary itself is not throttled
            self._emit(Event(t=t, tick=tick, kind="refused", rule="flood",
                             detail=f"{n - REFUSED_EVENTS_PER_TICK} more requests refused in this tick, not listed "
                                    f"(the first {REFUSED_EVENTS_PER_TICK} are)"))
        for p in self._perturbation_inbox.take():
            if self._apply_wrench is None:
                if self.stack.publish_inputs:  # in process, and the bridge cannot apply it
                    self._event(Event(t=t, tick=self.tick_count, kind="refused", rule="perturbation",
                                      detail=f"the bridge cannot apply external forces (body {p.body!r})"))
                continue
            try:
                self._apply_wrench(p.body, p.force, p.torque)
            except LocokitError as exc:
                self._event(Event(t=t, tick=self.tick_count, kind="refused", rule="perturbation", detail=str(exc)))
        for msg in self._twist_inbox.take():
            if self.gate.accepts(msg.source):
                self.twist = np.array([msg.vx, msg.vy, msg.wz])
            else:
                self.refused_twists += 1
        start = self.stack.attack_start_s
        if self.stack.attack_source is not None and start is not None and t >= start - 1e-9:
            self.stack.attack_start_s = None   # once
            self._set_armed(True, t, f"--attack {self.stack.attack_source.name} at {start:g} s")
        if self._startup_walk and self.mode == "stand" and t - self._stand_t0 >= self.robot.stand.ramp_s:
            self._startup_walk = False
            self._request("walk", "startup: stand ramp done")

    def _mode_requests(self, t: float) -> None:
        requests = self._mode_inbox.take()
        estop, self._estop = self._estop, None
        if estop is not None and not any(r is estop for r in requests):   # overflowed: it came before them all
            requests.insert(0, estop)
        for req in requests:
            source = req.source or "unknown"
            # An e-stop counts from anyone; everything else only from the operator, once one is in charge.
            if req.mode != "damp" and not self.gate.accepts(req.source):
                self._event(Event(t=t, tick=self.tick_count, kind="refused", rule="operator",
                                  detail=f"{req.mode} from {source!r}: {self.gate.operator!r} is the operator"))
                continue
            if req.mode == "reset" and self.mode == "damp" and self.watchdog is not None:
                reasons = self.watchdog.persisting(t, self.tick_count, self._last_frame, self._last_estimate,
                                                   self.gate.heartbeat_age(t), self.gate.operator)
                if reasons:
                    self._event(Event(t=t, tick=self.tick_count, kind="refused", rule="reset",
                                      detail="the cause persists: " + "; ".join(reasons)))
                    continue
            self._startup_walk = False  # an operator has taken charge of the modes
            self._request(req.mode, f"operator request from {source}")

    def _operator_request(self, req: OperatorRequest, t: float) -> None:
        decision = self.gate.request(req.action, req.source, t)
        if not decision.accepted:
            self._event(Event(t=t, tick=self.tick_count, kind="refused", rule=decision.rule, detail=decision.detail))
        elif req.action in ("arm_attack", "disarm_attack"):
            armed = req.action == "arm_attack"
            if armed == self.attack_armed:
                self._event(Event(t=t, tick=self.tick_count, kind="refused", rule="attack",
                                  detail=f"{req.action}: already {'armed' if armed else 'disarmed'}"))
            else:
                self._set_armed(armed, t, decision.detail)
        else:
            self._event(Event(t=t, tick=self.tick_count, kind="operator", rule=decision.rule,
                              detail=decision.detail))
            if decision.rule == "release" and self.mode in ("stand", "walk"):
                self._trip("operator", t, detail=f"the operator released control in {self.mode}")

    def _set_armed(self, armed: bool, t: float, detail: str) -> None:
        self.attack_armed = armed
        self._attack_armed_at = None
        if armed and self.stack.attack_source is not None:
            self.stack.attack_source.reset(np.random.default_rng([self.stack.seed, self.tick_count]))
        self._event(Event(t=t, tick=self.tick_count, kind="attack", rule="armed" if armed else "disarmed",
                          detail=detail))

    def _attack_step(self, t: float, truth: GroundTruth | None) -> None:
        """The attack of this tick: a proposal (while armed, moving, and fresh) through the envelope."""
        if self.attack_armed and self.mode == "damp":   # a stop ends the attack; it ramps down from here
            self._set_armed(False, t, f"trip: {self.trip_rule or 'damp'}")
        proposal = None
        if self.attack_armed and self.mode in ("stand", "walk"):
            source = self.stack.attack_source
            if source is not None:
                if self._attack_armed_at is None:
                    self._attack_armed_at = t
                seen, state = None, self._last_estimate
                if self.stack.attack_sees_truth:   # this tick's truth, as _sense read it (None without a frame)
                    state = estimate_from_truth(truth) if truth is not None else None
                if state is not None and self._last_frame is not None:
                    seen = observation_from_bus(state, self._last_frame, self.twist)
                proposal = source.propose(t - self._attack_armed_at, seen)
            else:
                msg = self._attack_inbox.latest()
                if msg is not None and msg.armed and t - self._attack_heard <= self.robot.attack.expiry_s:
                    proposal = AttackVector(msg.command, msg.orientation_error, msg.base_force, msg.foot_forces)
        self._attack_proposed = proposal.flat() if proposal is not None else self._empty
        self.attack = self.envelope.step(proposal)
        if self._attack_forces is not None:
            self._attack_forces(self.attack.base_force, self.attack.foot_forces)

    def _joint_state(self, frame: SensorFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, dq, tau in the robot config's joint order, whatever order the bridge sends."""
        order = self._frame_order.indices(frame.joint_names)
        return frame.q[order], frame.dq[order], frame.tau[order]

    def _command(self, t: float, q: np.ndarray, dq: np.ndarray, estimate) -> JointCommand:
        n = len(self.joint_names)
        zeros = np.zeros(n)
        if self.mode == "stand":
            if self._stand_from is None:
                self._stand_from = q.copy()
            s = min(1.0, (t - self._stand_t0) / self.robot.stand.ramp_s)
            q_des = self._stand_from + s * (self.default_q - self._stand_from)
            st = self.robot.stand
            return self._joint_command(t, q_des, zeros, np.full(n, st.kp), np.full(n, st.kd))
        if self.mode == "walk":
            assert self.policy is not None
            command = np.clip(self.twist + self.attack.command, self.command_low, self.command_high)
            obs = self.obs.build(
                base_lin_vel_body=estimate.base_lin_vel_body, base_ang_vel_body=estimate.base_ang_vel_body,
                base_quat_wxyz=with_orientation_error(estimate.base_quat, self.attack.orientation_error),
                command_vxvywz=command, q=q, dq=dq,
            )
            # A nan must never reach the policy or the motors, watchdog on or off.
            trip = Watchdog.check_values("observation", obs)
            if trip is None:
                action = self.policy.act(obs)
                self._tick_io = (command, obs.copy(), action)
                trip = Watchdog.check_values("policy action", action)
            if trip is not None:
                self._check(trip, t)
                return self._damping(t, q)
            clipped = np.clip(action, -self.policy.contract.action_clip, self.policy.contract.action_clip)
            self._tick_io = (command, self._tick_io[1], clipped)
            self.obs.record_action(clipped)
            return self._joint_command(t, self.obs.joint_targets(clipped), zeros, self.policy_kp, self.policy_kd)
        return self._damping(t, q)  # idle and damp both damp (only damp is latched)

    def _damping(self, t: float, q: np.ndarray) -> JointCommand:
        n = len(self.joint_names)
        return self._joint_command(t, q.copy(), np.zeros(n), np.zeros(n), np.full(n, self.robot.damp.kd))

    def _joint_command(self, t, q_des, dq_des, kp, kd) -> JointCommand:
        return JointCommand(t=t, tick=self.tick_count, joint_names=self.joint_names, q_des=q_des, dq_des=dq_des,
                            kp=kp, kd=kd, tau_ff=np.zeros(len(self.joint_names)))

    def _safe_damping(self, t: float) -> JointCommand | None:
        """Damping to the bridge, whatever state the tick is in; None if the bridge cannot take it."""
        try:
            q = self._joint_state(self._last_frame)[0] if self._last_frame is not None else self.default_q.copy()
        except ValueError:
            q = self.default_q.copy()
        try:
            return self.stack.bridge.write(self._damping(t, q))
        except Exception:  # the bridge itself is broken: it damps on its own after its timeout
            log.exception("could not send damping to the bridge")
            return None

    def _request(self, what: str, cause: str) -> None:
        tr = self.modes.request(what, cause)
        t = self.stack.clock.now()
        if not tr.allowed:
            self._event(Event(t=t, tick=self.tick_count, kind="refused", rule="mode", detail=f"{what}: {tr.reason}"))
            return
        if tr.new == "stand":
            self._stand_from, self._stand_t0 = None, t
            if tr.old == "idle" and self.stack.estimator is not None:
                # Idle is damped and at rest; lying there with unloaded feet the filter has had no leg updates,
                # so its velocity uncertainty grew without bound. Standing up starts from a fresh estimate.
                self.stack.estimator.reset()
        if tr.new == "walk":
            self.policy.reset()
            self.obs.reset()
        if tr.new == "idle":
            self.trip_rule = ""
            if self.stack.estimator is not None and what == "reset":
                self.stack.estimator.reset()  # a diverged estimate is not carried past the operator's reset
            if self.watchdog is not None and what == "reset":
                self.watchdog.reset()
            reset_faults = getattr(self.stack.bridge, "reset_faults", None)   # a bridge that latches its faults
            if reset_faults is not None and what == "reset":
                reset_faults()
        kind = "reset" if what == "reset" else "mode"
        self._event(Event(t=t, tick=self.tick_count, kind=kind, rule=tr.new, detail=f"{tr.old} -> {tr.new}: {cause}"))

    def _trip(self, rule: str, t: float, value: float = 0.0, threshold: float = 0.0, detail: str = "") -> None:
        if self.mode != "damp":
            self.trip_rule = rule
            self._event(Event(t=t, tick=self.tick_count, kind="trip", rule=rule, value=value, threshold=threshold,
                              detail=detail))
            self._request("damp", f"trip: {rule}")

    def _event(self, event: Event) -> None:
        if event.kind == "refused":   # a flood of refused requests must not flood the bus, the log and the tick
            tick, n = self._refused
            n = n + 1 if tick == event.tick else 1
            self._refused = (event.tick, n)
            if n > REFUSED_EVENTS_PER_TICK:
                return
        self._emit(event)

    def _emit(self, event: Event) -> None:
        log.info("event %s %s %s", event.kind, event.rule, event.detail)
        self.stats.record_event(event)
        self._monitor.publish(self._key["events"], event)

    def _publish(self, t, truth, estimate, command) -> None:
        tr, key = self._monitor, self._key
        if self.stack.publish_inputs:
            if self._last_frame is not None:
                tr.publish(key["sensors"], self._last_frame)
            if truth is not None:
                tr.publish(key["truth"], truth)
        if estimate is not None:
            tr.publish(key["state"], estimate)
        if command is not None and self.stack.publish_inputs:
            # an inline bridge took the command directly; record what it applied
            tr.publish(key["joint_command"], command)
        tilt = tilt_rad(estimate.base_quat) if estimate is not None else math.nan
        timing = self.stats.last_timing()
        tr.publish(key["status"], Status(
            t=t, tick=self.tick_count, mode=self.mode, loop_rate_hz=timing["rate_hz"],
            period_error_ms=timing["period_error_ms"], compute_ms=timing["compute_ms"],
            missed_deadlines=self.stats.missed, tilt_rad=tilt,
            estimator_healthy=bool(estimate.healthy) if estimate is not None else False,
            attack_armed=self.attack_armed, trip_rule=self.trip_rule, operator=self.gate.operator,
            watchdog=self.watchdog is not None, twist=self.twist,
        ))
        a = self.attack
        tr.publish(key["attack/applied"], AttackFrame(
            t=t, tick=self.tick_count, armed=self.attack_armed, command=a.command,
            orientation_error=a.orientation_error, base_force=a.base_force, foot_forces=a.foot_forces))
        if self.stack.record_ticks:
            cmd, obs, action = self._tick_io
            counts = self.envelope.counts
            tr.publish(key["tick"], TickRecord(
                t=t, tick=self.tick_count, mode=self.mode, command=cmd, observation=obs, action=action,
                watchdog=self.watchdog is not None, trip_rule=self.trip_rule, compute_ms=timing["compute_ms"],
                attack_proposed=self._attack_proposed, attack_clamped=counts.clamped,
                attack_rate_limited=counts.rate_limited))
        if truth is not None:
            settled = self.mode == "stand" and t - self._stand_t0 >= self.robot.stand.ramp_s + SETTLE_S
            fell = self.stats.record_truth(truth, t, self.mode, settled, self.robot.fall_tilt_rad)
            if fell is not None:
                self._event(Event(t=t, tick=self.tick_count, kind="fall", rule=fell[0], value=fell[1],
                                  threshold=fell[2], detail="from ground truth"))
