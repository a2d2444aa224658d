"""The console's velocity command: limits from the policy contract and a rate-limited ramp. Pure, no I/O."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from bus.errors import ConfigError

# The contract's [commands] keys, in the order of Twist's fields.
RANGE_KEYS = ("lin_vel_x", "lin_vel_y", "ang_vel_z")


@dataclass(frozen=True, slots=True)
class Twist:
    """A base-frame velocity: vx forward m/s, vy left m/s, wz yaw rate rad/s (left positive)."""

    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0

    def is_zero(self) -> bool:
        return self.vx == 0.0 and self.vy == 0.0 and self.wz == 0.0


ZERO = Twist()


@dataclass(frozen=True, slots=True)
class TwistLimits:
    """Closed ranges (low, high) per axis; (0, 0) on every axis means the twist is disabled (no policy)."""

    vx: tuple[float, float] = (0.0, 0.0)
    vy: tuple[float, float] = (0.0, 0.0)
    wz: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("vx", "vy", "wz"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 <= hi):
                raise ConfigError(f"twist limits {name}: expected finite low <= 0 <= high, got ({lo}, {hi})")

    @classmethod
    def from_command_ranges(cls, ranges: Mapping[str, tuple[float, float]]) -> TwistLimits:
        """Limits from a policy contract's `command_ranges` ({"lin_vel_x": (lo, hi), ...})."""
        missing = [k for k in RANGE_KEYS if k not in ranges]
        if missing:
            raise ConfigError(f"command ranges: expected the keys {list(RANGE_KEYS)}, missing {missing}")
        # A range that excludes 0 (e.g. forward only, 0.2..1.0) still needs 0 reachable: the console
        # must always be able to command "stop", so the range is widened to include it.
        vx, vy, wz = ((min(ranges[k][0], 0.0), max(ranges[k][1], 0.0)) for k in RANGE_KEYS)
        return cls(vx=vx, vy=vy, wz=wz)

    @property
    def enabled(self) -> bool:
        return any(lo != 0.0 or hi != 0.0 for lo, hi in (self.vx, self.vy, self.wz))


def _clip(value: float, bounds: tuple[float, float]) -> float:
    if not math.isfinite(value):   # min/max would pass a NaN through (or make it a bound): no command is 0
        return min(max(0.0, bounds[0]), bounds[1])
    return min(max(value, bounds[0]), bounds[1])


def clamp(twist: Twist, limits: TwistLimits) -> Twist:
    """The twist with each axis clipped into its range."""
    return Twist(_clip(twist.vx, limits.vx), _clip(twist.vy, limits.vy), _clip(twist.wz, limits.wz))


def nudge(target: Twist, limits: TwistLimits, dvx: float = 0.0, dvy: float = 0.0, dwz: float = 0.0) -> Twist:
    """The target moved by one key press, clamped; rounded so that repeated 0.1 steps land on 0 exactly."""
    moved = Twist(round(target.vx + dvx, 6), round(target.vy + dvy, 6), round(target.wz + dwz, 6))
    return clamp(moved, limits)


def ramp(sent: Twist, target: Twist, dt_s: float, max_accel_mps2: float, max_yaw_accel_radps2: float) -> Twist:
    """One step of the sent command toward the target.

    The planar change is limited by its length (so a diagonal accelerates no harder than a straight
    line), the yaw change on its own; a target within reach this step is reached exactly.
    """
    if not dt_s > 0.0:
        return sent
    # a component of the target that is no number holds what was sent
    target = Twist(*(t if math.isfinite(t) else s for t, s in zip((target.vx, target.vy, target.wz),
                                                                  (sent.vx, sent.vy, sent.wz), strict=True)))
    dvx, dvy = target.vx - sent.vx, target.vy - sent.vy
    step = max_accel_mps2 * dt_s
    dist = math.hypot(dvx, dvy)
    if dist > step:
        vx, vy = sent.vx + dvx * step / dist, sent.vy + dvy * step / dist
    else:
        vx, vy = target.vx, target.vy
    yaw_step = max_yaw_accel_radps2 * dt_s
    dwz = target.wz - sent.wz
    wz = target.wz if abs(dwz) <= yaw_step else sent.wz + math.copysign(yaw_step, dwz)
    return Twist(vx, vy, wz)
