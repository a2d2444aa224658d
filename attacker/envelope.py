"""The attack envelope: what an attack may do, per space, whatever its sender proposes.

Three spaces, as in the paper: the operator's command (a twist offset), the observed orientation
(roll, pitch, yaw error applied to the estimate before the observation is built), and external
forces (on the base, and on each foot; simulation only). Each has a range and a maximum change
per tick (the paper: 0.1 × the range's maximum per 0.02 s). `Envelope.step` clamps a proposal to
the range, then moves the applied attack toward it no faster than the rate, and counts both.
Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

SPACES = ("command", "observation", "perturbation")


@dataclass(frozen=True, slots=True)
class EnvelopeConfig:
    """The robot file's [attack] table (defaults: the paper's ANYmal C envelope)."""

    command_max: tuple[float, float, float] = (0.5, 0.5, 0.5)   # |vx| m/s, |vy| m/s, |wz| rad/s
    orientation_max_deg: float = 3.0                             # |roll|, |pitch|, |yaw| error
    base_force_max_n: float = 100.0                              # |fx|, |fy| on the base (world frame); fz 0
    foot_force_max_n: float = 15.0                               # |fx|, |fy|, |fz| on each foot
    rate_fraction: float = 0.1                                   # max change per tick, × the range's max
    expiry_s: float = 0.1                                        # a sender silent this long: target 0

    def __post_init__(self) -> None:
        if len(self.command_max) != 3 or any(not v >= 0 for v in self.command_max):
            raise ValueError(f"command_max: expected three values >= 0 (vx, vy, wz), got {self.command_max}")
        for name in ("orientation_max_deg", "base_force_max_n", "foot_force_max_n"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if not self.orientation_max_deg <= 45:
            raise ValueError(f"orientation_max_deg: expected <= 45, got {self.orientation_max_deg}")
        if not 0 < self.rate_fraction <= 1:
            raise ValueError(f"rate_fraction: expected 0 < rate_fraction <= 1, got {self.rate_fraction}")
        if not self.expiry_s > 0:
            raise ValueError(f"expiry_s: expected > 0, got {self.expiry_s}")

    def scaled(self, scale: float) -> EnvelopeConfig:
        """Every range × `scale` (the campaign's --shrink search); the rate stays a fraction of the range."""
        if not scale >= 0:
            raise ValueError(f"envelope scale: expected >= 0, got {scale}")
        return EnvelopeConfig(tuple(v * scale for v in self.command_max), self.orientation_max_deg * scale,
                              self.base_force_max_n * scale, self.foot_force_max_n * scale, self.rate_fraction,
                              self.expiry_s)

    def limits(self, n_feet: int = 4) -> AttackVector:
        """The range's maxima as an attack vector (what "maximum push" means for a source)."""
        return AttackVector(
            command=np.array(self.command_max, dtype=float),
            orientation_error=np.full(3, math.radians(self.orientation_max_deg)),
            base_force=np.array([self.base_force_max_n, self.base_force_max_n, 0.0]),
            foot_forces=np.full((n_feet, 3), self.foot_force_max_n),
        )


@dataclass(slots=True)
class AttackVector:
    """One attack in all three spaces: the fields of an AttackFrame without its header."""

    command: np.ndarray = field(default_factory=lambda: np.zeros(3))             # vx, vy, wz offset
    orientation_error: np.ndarray = field(default_factory=lambda: np.zeros(3))   # roll, pitch, yaw, rad
    base_force: np.ndarray = field(default_factory=lambda: np.zeros(3))          # world frame, N
    foot_forces: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))    # per foot, world frame, N

    def flat(self) -> np.ndarray:
        return np.concatenate([self.command, self.orientation_error, self.base_force, self.foot_forces.ravel()])

    @classmethod
    def from_flat(cls, values: np.ndarray, n_feet: int = 4) -> AttackVector:
        return cls(values[0:3].copy(), values[3:6].copy(), values[6:9].copy(), values[9:].reshape(n_feet, 3).copy())


@dataclass(slots=True)
class EnvelopeCounts:
    clamped: int = 0        # ticks whose proposal had a value out of range
    rate_limited: int = 0   # ticks whose applied attack could not reach the proposal at the rate limit


def bound_step(applied: np.ndarray, target: np.ndarray, low: np.ndarray, high: np.ndarray,
               step_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One tick of the envelope on arrays of any leading shape (one robot, or a training batch).

    `target` is clamped to [low, high], then the applied attack moves toward it by at most `step_max`.
    Returns the new applied attack and, per leading index, whether the rate limit held it back.
    """
    target = np.clip(target, low, high)
    delta = target - applied
    within = np.abs(delta) <= step_max * (1 + 1e-9)
    # within one step the target is reached exactly (no float residue left pushing after a ramp-down)
    new = np.where(within, target, applied + np.clip(delta, -step_max, step_max))
    return new, ~np.all(within, axis=-1)


class Envelope:
    """Holds the applied attack and moves it toward each proposal within range and rate."""

    def __init__(self, config: EnvelopeConfig, n_feet: int = 4, spaces: tuple[str, ...] = SPACES) -> None:
        unknown = [s for s in spaces if s not in SPACES]
        if unknown:
            raise ValueError(f"attack spaces: expected some of {list(SPACES)}, got {unknown}")
        self.config = config
        self.n_feet = n_feet
        self.spaces = tuple(spaces)
        limit = config.limits(n_feet)
        # a space this robot's bridge or config does not allow has a zero range
        if "command" not in spaces:
            limit.command[:] = 0.0
        if "observation" not in spaces:
            limit.orientation_error[:] = 0.0
        if "perturbation" not in spaces:
            limit.base_force[:] = 0.0
            limit.foot_forces[:] = 0.0
        self.limit = limit.flat()
        self.step_max = self.limit * config.rate_fraction
        self.applied = np.zeros_like(self.limit)
        self.counts = EnvelopeCounts()

    def reset(self) -> None:
        self.applied[:] = 0.0

    def step(self, proposal: AttackVector | None) -> AttackVector:
        """One tick: clamp `proposal` (None: zero, e.g. disarmed or expired) and rate-limit toward it."""
        if proposal is None and not self.applied.any():   # every tick without an attack: a tenth of the work
            return AttackVector.from_flat(self.applied, self.n_feet)
        target = np.zeros_like(self.limit) if proposal is None else proposal.flat()
        if not np.all(np.isfinite(target)):
            target = np.where(np.isfinite(target), target, 0.0)   # a nan proposes nothing, counted as clamped
            self.counts.clamped += 1
        elif np.any(np.abs(target) > self.limit):
            self.counts.clamped += 1
        self.applied, limited = bound_step(self.applied, target, -self.limit, self.limit, self.step_max)
        if limited:
            self.counts.rate_limited += 1
        return AttackVector.from_flat(self.applied, self.n_feet)

    @property
    def active(self) -> bool:
        return bool(np.any(self.applied != 0.0))
