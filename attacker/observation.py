"""What a learned adversary observes each tick, and how to fill it from the bus's messages.

The daemon fills it from its estimate and sensor frame every tick; `locokit attack` fills it from
the `state`, `sensors` and `twist` it hears on the bus. Both go through `observation_from_bus`, so
an adversary sees the same thing in either place. The orientation is the estimate as published,
before any orientation error the attack itself adds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bus.messages import SensorFrame, StateEstimate, TwistCommand


@dataclass(frozen=True, slots=True)
class AttackObservation:
    """One tick's state as an adversary sees it. Per-joint arrays follow `joint_names` (URDF names)."""

    base_lin_vel_body: np.ndarray   # (3,) m/s, base frame
    base_ang_vel_body: np.ndarray   # (3,) rad/s, base frame
    base_quat: np.ndarray           # (4,) (w, x, y, z), base to world
    command: np.ndarray             # (3,) the operator's twist vx m/s, vy m/s, wz rad/s (before any attack)
    joint_names: tuple[str, ...]
    joint_pos: np.ndarray           # (n,) rad
    joint_vel: np.ndarray           # (n,) rad/s

    def __post_init__(self) -> None:
        for name, size in (("base_lin_vel_body", 3), ("base_ang_vel_body", 3), ("base_quat", 4), ("command", 3)):
            if (got := np.shape(getattr(self, name))) != (size,):
                raise ValueError(f"AttackObservation.{name}: expected shape ({size},), got {got}")
        n = len(self.joint_names)
        for name in ("joint_pos", "joint_vel"):
            if np.shape(getattr(self, name)) != (n,):
                raise ValueError(f"AttackObservation.{name}: expected shape ({n},) (one per joint name), "
                                 f"got {np.shape(getattr(self, name))}")


def observation_from_bus(estimate: StateEstimate, frame: SensorFrame,
                         twist: TwistCommand | Sequence[float] | None) -> AttackObservation:
    """An observation from the newest estimate, sensor frame and operator twist.

    `twist` may be the message, a (vx, vy, wz) triple (the daemon's own command), or None when no
    operator has sent one: the daemon then commands zero, so zero is what the adversary sees.
    """
    if twist is None:
        command = np.zeros(3)
    elif isinstance(twist, TwistCommand):
        command = np.array([twist.vx, twist.vy, twist.wz], dtype=float)
    else:
        command = np.asarray(twist, dtype=float).reshape(3)
    return AttackObservation(
        base_lin_vel_body=np.asarray(estimate.base_lin_vel_body, dtype=float),
        base_ang_vel_body=np.asarray(estimate.base_ang_vel_body, dtype=float),
        base_quat=np.asarray(estimate.base_quat, dtype=float),
        command=command,
        joint_names=tuple(frame.joint_names),
        joint_pos=np.asarray(frame.q, dtype=float),
        joint_vel=np.asarray(frame.dq, dtype=float),
    )


def heading(quat_wxyz: np.ndarray) -> np.ndarray:
    """(cos ψ, sin ψ) of the yaw ψ of base-to-world quaternions (..., 4): the base's x axis in the world's x-y."""
    w, x, y, z = np.moveaxis(np.asarray(quat_wxyz, dtype=float), -1, 0)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
