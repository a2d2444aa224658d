"""The `truth` estimator (simulation only): the estimate is the simulator's ground truth."""

from __future__ import annotations

import numpy as np

from bus.messages import GroundTruth, StateEstimate

_ZERO3 = np.zeros(3)


def estimate_from_truth(truth: GroundTruth) -> StateEstimate:
    return StateEstimate(
        t=truth.t, tick=truth.tick, base_pos=truth.base_pos, base_quat=truth.base_quat,
        base_lin_vel_world=truth.base_lin_vel_world, base_lin_vel_body=truth.base_lin_vel_body,
        base_ang_vel_body=truth.base_ang_vel_body, foot_names=truth.foot_names,
        foot_contact=truth.foot_contact, estimator="truth", healthy=True, nis=0.0,
        nis_mean=0.0, gated=0, rejected=0, foot_force=np.full(len(truth.foot_names), np.nan), velocity_std=_ZERO3,
        gyro_bias=_ZERO3, accel_bias=_ZERO3,
    )
