"""legged_gym's flat-ground reward terms, one `_reward_<name>` per term, as mujoco_playground names them.

Each term maps a `RewardInputs` to a (num_envs,) float array, unscaled; `REWARDS` ties a term's name to its
function, and the batch environment multiplies it by the config's scale of the same name times the policy dt.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class RewardInputs:
    """One policy step's quantities; (num_envs, ...) arrays, joints in policy order."""

    commands: np.ndarray  # (n, 3) vx m/s, vy m/s, wz rad/s
    lin_vel_b: np.ndarray  # (n, 3) base linear velocity, base frame, m/s
    ang_vel_b: np.ndarray  # (n, 3) base angular velocity, base frame, rad/s
    projected_gravity: np.ndarray  # (n, 3) unit gravity in the base frame
    torques: np.ndarray  # (n, 12) N m, of the last physics step
    dof_pos: np.ndarray  # (n, 12) rad
    dof_vel: np.ndarray  # (n, 12) rad/s
    last_dof_vel: np.ndarray  # (n, 12) rad/s, one policy step earlier
    actions: np.ndarray  # (n, 12) clipped
    last_actions: np.ndarray  # (n, 12)
    soft_dof_limits: np.ndarray  # (12, 2) lower, upper, rad
    collisions: np.ndarray  # (n, k) bool, penalised geoms touching the floor
    feet_air_reward: np.ndarray  # (n,) legged_gym's air-time sum at first contact, s (see BatchEnv)
    terminated: np.ndarray  # (n,) bool, the episode ends this step on a fall (base contact or tilt), not a time-out
    dt: float  # policy step, s
    tracking_sigma: float


def _reward_tracking_lin_vel(r: RewardInputs) -> np.ndarray:
    error = np.sum(np.square(r.commands[:, :2] - r.lin_vel_b[:, :2]), axis=1)
    return np.exp(-error / r.tracking_sigma)


def _reward_tracking_ang_vel(r: RewardInputs) -> np.ndarray:
    return np.exp(-np.square(r.commands[:, 2] - r.ang_vel_b[:, 2]) / r.tracking_sigma)


def _reward_lin_vel_z(r: RewardInputs) -> np.ndarray:
    return np.square(r.lin_vel_b[:, 2])


def _reward_ang_vel_xy(r: RewardInputs) -> np.ndarray:
    return np.sum(np.square(r.ang_vel_b[:, :2]), axis=1)


def _reward_orientation(r: RewardInputs) -> np.ndarray:
    return np.sum(np.square(r.projected_gravity[:, :2]), axis=1)


def _reward_torques(r: RewardInputs) -> np.ndarray:
    return np.sum(np.square(r.torques), axis=1)


def _reward_dof_acc(r: RewardInputs) -> np.ndarray:
    return np.sum(np.square((r.last_dof_vel - r.dof_vel) / r.dt), axis=1)


def _reward_feet_air_time(r: RewardInputs) -> np.ndarray:
    return r.feet_air_reward


def _reward_collision(r: RewardInputs) -> np.ndarray:
    return np.sum(r.collisions, axis=1).astype(np.float64)


def _reward_action_rate(r: RewardInputs) -> np.ndarray:
    return np.sum(np.square(r.last_actions - r.actions), axis=1)


def _reward_dof_pos_limits(r: RewardInputs) -> np.ndarray:
    below = -np.minimum(r.dof_pos - r.soft_dof_limits[:, 0], 0.0)
    above = np.maximum(r.dof_pos - r.soft_dof_limits[:, 1], 0.0)
    return np.sum(below + above, axis=1)


def _reward_termination(r: RewardInputs) -> np.ndarray:
    return r.terminated.astype(np.float64)


# Added after only_positive_rewards' clip, as legged_gym does, so a fall costs something even on a step whose
# other terms sum below 0.
AFTER_CLIP = frozenset({"termination"})

REWARDS: dict[str, Callable[[RewardInputs], np.ndarray]] = {
    name.removeprefix("_reward_"): fn for name, fn in globals().items() if name.startswith("_reward_")
}
