"""The watchdog: rules that stop the robot before it falls or when the loop cannot be trusted.

Pure bookkeeping over one tick's measurements. Each check returns a `Trip` (the rule, the
measured value, the threshold and why) or None; the daemon latches damp on the first trip of
a tick, before the command leaves. Every threshold is in the robot file's `[watchdog]` table
(docs/safety.md has the defaults and how they were chosen).

Rules and the modes they watch:
- motion (stand and walk): tilt, ang_rate, fall_predict, torque; joint_limit once the stand ramp
  is done (a robot starting folded up sits near its limits);
- inputs (every mode but damp): stale_sensors, stale_command, bridge_fault, non_finite, overrun,
  heartbeat; the estimator's own health (stand and walk) is the `estimator` rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bus.quaternion import gravity_in_base

RULES = ("tilt", "ang_rate", "fall_predict", "joint_limit", "torque", "stale_sensors", "stale_command",
         "bridge_fault", "non_finite", "overrun", "estimator", "heartbeat", "operator", "exception")
# Rules whose cause is a condition that can still hold when the operator asks for a reset.
# Ages measured in whole ticks come out a hair under k × period in floating point.
TICK_ROUNDING_S = 1e-9
CONDITIONS = ("tilt", "ang_rate", "fall_predict", "stale_sensors", "stale_command", "bridge_fault", "heartbeat")


@dataclass(frozen=True, slots=True)
class WatchdogConfig:
    """The robot file's [watchdog] table. Angles in degrees in the file, as operators think of them."""

    tilt_deg: float = 50.0               # angle of projected gravity from the base's -z
    ang_rate_rad_s: float = 6.5          # norm of the base angular rate
    # Predictive fall check: tilt + tilt rate × horizon (tilting further only) at or above this angle, once the
    # tilt itself is past a floor (0: no floor).
    fall_predict_horizon_s: float = 0.1
    fall_predict_tilt_deg: float = 40.0
    fall_predict_min_tilt_deg: float = 0.0
    # Soft limits: the URDF position limits moved this far inwards (> 0) or outwards (< 0). Walking in MuJoCo
    # presses joints up to 0.10 rad into their (soft) URDF stops, hence outwards by default.
    joint_limit_margin_rad: float = -0.15
    torque_limit_fraction: float = 0.98   # |tau| at this fraction of the URDF effort limit is saturated
    torque_saturated_ticks: int = 25      # ...for this many consecutive ticks (0.5 s at 50 Hz)
    # No new sensor frame for this long. Frames are looked at once a tick, so at 50 Hz 0.04 s trips on the
    # second tick without one: within 3 ticks of a bridge that died.
    sensor_timeout_s: float = 0.04
    stale_command_s: float = 0.1          # the bridge's last applied command is this much older than ours
    max_consecutive_overruns: int = 3     # ticks in a row that missed their deadline (real time only)
    heartbeat_timeout_s: float = 0.25     # the operator console's heartbeat, once a console is in charge

    def __post_init__(self) -> None:
        checks = {
            "tilt_deg": 0 < self.tilt_deg < 90,
            "ang_rate_rad_s": self.ang_rate_rad_s > 0,
            "fall_predict_horizon_s": 0 <= self.fall_predict_horizon_s <= 2,
            "fall_predict_tilt_deg": 0 < self.fall_predict_tilt_deg < 90,
            "fall_predict_min_tilt_deg": 0 <= self.fall_predict_min_tilt_deg <= self.fall_predict_tilt_deg,
            "joint_limit_margin_rad": -0.5 <= self.joint_limit_margin_rad <= 0.5,
            "torque_limit_fraction": 0 < self.torque_limit_fraction <= 1,
            # Upper bounds too: a timeout of minutes turns its rule off in silence, which only `--watchdog off`
            # may do, in simulation. Half a second blind is 25 ticks at 50 Hz: a robot walking is down by then.
            "torque_saturated_ticks": 1 <= self.torque_saturated_ticks <= 250,
            "sensor_timeout_s": 0 < self.sensor_timeout_s <= 0.5,
            "stale_command_s": 0 < self.stale_command_s <= 0.5,
            "max_consecutive_overruns": 1 <= self.max_consecutive_overruns <= 50,
            "heartbeat_timeout_s": 0 < self.heartbeat_timeout_s <= 2.0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"{bad[0]}: out of range, got {getattr(self, bad[0])} (docs/safety.md lists the ranges)")


@dataclass(frozen=True, slots=True)
class Trip:
    rule: str
    value: float
    threshold: float
    detail: str


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Per joint, in the robot's joint order: URDF position limits (rad) and effort limits (N·m)."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    effort_nm: np.ndarray


def tilt_and_rate(quat_wxyz: np.ndarray, ang_vel_b: np.ndarray) -> tuple[float, float]:
    """Tilt (rad, 0 upright) and its rate (rad/s, > 0 tilting further) from orientation and body rate.

    With g the world's down axis in the base frame, dg/dt = g × ω, and cos(tilt) = -g_z, so
    d(tilt)/dt = (g_x ω_y - g_y ω_x) / sin(tilt): the gyro's rate, with no finite-difference lag.
    """
    gx, gy, gz = gravity_in_base(*(float(v) for v in quat_wxyz))
    tilt = math.acos(max(-1.0, min(1.0, -gz)))
    s = math.hypot(gx, gy)
    rate = (gx * float(ang_vel_b[1]) - gy * float(ang_vel_b[0])) / s if s > 1e-6 else 0.0
    return tilt, rate


class Watchdog:
    """Evaluates the rules; holds the little state some of them need (frame age, run lengths)."""

    def __init__(self, config: WatchdogConfig, limits: JointLimits, joint_names: tuple[str, ...],
                 period_s: float) -> None:
        self.config = config
        self.joint_names = tuple(joint_names)
        self.period_s = period_s
        m = config.joint_limit_margin_rad
        self.soft_lower = limits.lower_rad + m
        self.soft_upper = limits.upper_rad - m
        self.torque_limit = limits.effort_nm * config.torque_limit_fraction
        self._tilt_rad = math.radians(config.tilt_deg)
        self._predict_rad = math.radians(config.fall_predict_tilt_deg)
        self._predict_floor_rad = math.radians(config.fall_predict_min_tilt_deg)
        self._frame_t: float | None = None     # the bridge's time stamp of the newest frame seen
        self._frame_seen_t: float | None = None  # our clock when it was first seen
        self.reset()

    def reset(self) -> None:
        """The operator's reset: run lengths start again (the frame's age does not)."""
        self.saturated_ticks = 0
        self.overruns_in_a_row = 0

    # -- inputs ----------------------------------------------------------------------------
    def frame_age(self, t: float, frame_t: float) -> float:
        """Seconds on our clock since the bridge's frame last changed (0 for a new frame)."""
        if frame_t != self._frame_t or self._frame_seen_t is None:
            self._frame_t, self._frame_seen_t = frame_t, t
        return t - self._frame_seen_t

    def check_inputs(self, t: float, tick: int, frame, q: np.ndarray, dq: np.ndarray) -> Trip | None:
        c = self.config
        if not math.isfinite(frame.t):   # NaN never equals the last stamp: every frame would look new
            return Trip("non_finite", 1.0, 0.0, f"sensor frame t: non-finite time stamp {frame.t}")
        age = self.frame_age(t, frame.t)
        if age >= c.sensor_timeout_s - TICK_ROUNDING_S:
            return Trip("stale_sensors", age, c.sensor_timeout_s,
                        f"no new sensor frame for {age * 1e3:.0f} ms (last bridge time {frame.t:.3f} s)")
        if frame.bridge_fault:
            return Trip("bridge_fault", 1.0, 0.0, f"the bridge reports: {frame.bridge_fault}")
        for name, values in (("q", q), ("dq", dq), ("tau", frame.tau), ("gyro", frame.gyro),
                             ("accel", frame.accel), ("imu_quat", frame.imu_quat)):
            trip = _non_finite(f"sensor frame {name}", values, self.joint_names if len(values) == len(q) else None)
            if trip is not None:
                return trip
        trip = self._stale_command(tick, frame.command_tick)
        if trip is not None:
            return trip
        return None

    def _stale_command(self, tick: int, command_tick: int) -> Trip | None:
        # The bridge stamps each frame with the tick of the command it last applied; ours go one per tick,
        # so a frame read at tick k normally carries k - 1.
        lag_s = (tick - 1 - command_tick) * self.period_s
        if lag_s > self.config.stale_command_s:
            applied = "none yet" if command_tick < 0 else f"tick {command_tick}"
            return Trip("stale_command", lag_s, self.config.stale_command_s,
                        f"the bridge's last applied command is {lag_s * 1e3:.0f} ms old ({applied}, now tick {tick})")
        return None

    def record_overrun(self, missed: int) -> None:
        """After each real-time tick: how many deadlines it missed (0 when on time)."""
        self.overruns_in_a_row = self.overruns_in_a_row + 1 if missed else 0

    def check_overruns(self) -> Trip | None:
        n, limit = self.overruns_in_a_row, self.config.max_consecutive_overruns
        if n >= limit:
            return Trip("overrun", n, limit, f"{n} ticks in a row missed their deadline")
        return None

    def check_heartbeat(self, age_s: float | None, operator: str, shared: str = "") -> Trip | None:
        """`age_s`: since the operator's last heartbeat arrived (None: no console in charge). `shared`: why the
        operator's heartbeats seem to come from two consoles ('' if not): then neither has a dead-man."""
        limit = self.config.heartbeat_timeout_s
        if age_s is not None and age_s >= limit:
            return Trip("heartbeat", age_s, limit,
                        f"no heartbeat from operator console {operator!r} for {age_s * 1e3:.0f} ms")
        return Trip("heartbeat", 0.0, 0.0, shared) if shared else None

    # -- motion ----------------------------------------------------------------------------
    def _attitude(self, estimate) -> list[Trip]:
        """The tilt (or, below it, the predicted fall) and angular-rate rules that hold for this estimate."""
        c = self.config
        trips = []
        tilt, rate = tilt_and_rate(estimate.base_quat, estimate.base_ang_vel_body)
        predicted = tilt + max(rate, 0.0) * c.fall_predict_horizon_s
        if tilt >= self._tilt_rad:
            trips.append(Trip("tilt", math.degrees(tilt), c.tilt_deg, f"tilt {math.degrees(tilt):.1f} deg"))
        elif tilt >= self._predict_floor_rad and predicted >= self._predict_rad:
            trips.append(Trip("fall_predict", math.degrees(predicted), c.fall_predict_tilt_deg,
                              f"tilt {math.degrees(tilt):.1f} deg rising {math.degrees(rate):.0f} deg/s: "
                              f"{math.degrees(predicted):.1f} deg in {c.fall_predict_horizon_s:.2f} s"))
        w = estimate.base_ang_vel_body
        rate_norm = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
        if rate_norm >= c.ang_rate_rad_s:
            trips.append(Trip("ang_rate", rate_norm, c.ang_rate_rad_s, f"base angular rate {rate_norm:.2f} rad/s"))
        return trips

    def check_motion(self, estimate, q: np.ndarray, tau: np.ndarray, *, joint_limits: bool) -> Trip | None:
        c = self.config
        attitude = self._attitude(estimate)
        if attitude:
            return attitude[0]
        if joint_limits:
            below, above = self.soft_lower - q, q - self.soft_upper
            worst = int(np.argmax(np.maximum(below, above)))
            over = max(below[worst], above[worst])
            if over >= 0.0:
                side, limit = ("lower", self.soft_lower[worst]) if below[worst] >= above[worst] else (
                    "upper", self.soft_upper[worst])
                return Trip("joint_limit", float(q[worst]), float(limit),
                            f"{self.joint_names[worst]} at {q[worst]:.3f} rad, past its soft {side} limit "
                            f"{limit:.3f} rad")
        excess = np.abs(tau) - self.torque_limit
        if np.any(excess >= 0.0):
            self.saturated_ticks += 1
            if self.saturated_ticks >= c.torque_saturated_ticks:
                j = int(np.argmax(excess))
                return Trip("torque", float(abs(tau[j])), float(self.torque_limit[j]),
                            f"{self.joint_names[j]} at {abs(tau[j]):.1f} N·m, >= {c.torque_limit_fraction:.0%} of "
                            f"its limit, for {self.saturated_ticks} ticks")
        else:
            self.saturated_ticks = 0
        return None

    @staticmethod
    def check_values(what: str, values: np.ndarray) -> Trip | None:
        """non_finite: an observation or an action with a nan or inf in it."""
        return _non_finite(what, values, None)

    # -- reset -----------------------------------------------------------------------------
    def persisting(self, t: float, tick: int, frame, estimate, heartbeat_age_s: float | None,
                   operator: str) -> list[str]:
        """The condition rules that still hold now: a reset is refused while any does."""
        reasons = []
        if frame is None:
            reasons.append("stale_sensors: no sensor frame yet")
        else:
            age = t - self._frame_seen_t if self._frame_seen_t is not None else 0.0
            if age >= self.config.sensor_timeout_s - TICK_ROUNDING_S:
                reasons.append(f"stale_sensors: no new sensor frame for {age * 1e3:.0f} ms")
            if frame.bridge_fault:
                reasons.append(f"bridge_fault: {frame.bridge_fault}")
            if not math.isfinite(frame.t):
                reasons.append(f"non_finite: sensor frame time stamp {frame.t}")
            stale = self._stale_command(tick, frame.command_tick)
            if stale is not None:
                reasons.append(f"stale_command: {stale.detail}")
        if estimate is not None:
            reasons += [f"{trip.rule}: {trip.detail} (limit {trip.threshold:g}; the robot must be upright and still)"
                        for trip in self._attitude(estimate)]
        trip = self.check_heartbeat(heartbeat_age_s, operator)
        if trip is not None:
            reasons.append(f"heartbeat: {trip.detail}")
        return reasons


def _non_finite(what: str, values: np.ndarray, names: tuple[str, ...] | None) -> Trip | None:
    finite = np.isfinite(values)
    if finite.all():
        return None
    bad = np.flatnonzero(~finite)
    where = [names[i] for i in bad] if names is not None else bad.tolist()
    return Trip("non_finite", float(len(bad)), 0.0, f"{what}: non-finite at {where[:4]}"
                + (f" and {len(bad) - 4} more" if len(bad) > 4 else ""))
