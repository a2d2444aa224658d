"""The estimator against the simulator's ground truth, in the daemon (lockstep), the policy walking on it.

One session: stand ramp, then the run's policy walks a seeded sequence of commands (one every
`segment_s`, drawn from the policy's command ranges, lateral within ±0.4 m/s and forward within
0.8 m/s) while the `ekf` estimate feeds it, with the robot file's IMU noise and bias on. The state
and truth topics are compared tick by tick over the walk:

- velocity RMSE per axis, base frame; roll and pitch RMSE;
- yaw drift: the change of the yaw error from the first to the last tick, per minute;
- position drift: the horizontal distance between the estimated and true displacement at the end,
  as a share of the distance walked (the true path length);
- contact agreement with the simulator's foot contacts, gated blocks, unhealthy ticks.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from bus import topics
from bus.messages import GroundTruth, StateEstimate
from deploy.config import RunConfig
from deploy.policy_eval import DaemonSession, EvalSettings, command_ranges, evaluate_walk

TARGETS = {"vel_rmse_x": 0.05, "vel_rmse_y": 0.05, "roll_rmse_deg": 0.5, "pitch_rmse_deg": 0.5,
           "yaw_drift_deg_per_min": 2.0, "position_drift_pct": 3.0}


def with_ekf(cfg: RunConfig) -> RunConfig:
    return dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, estimator="ekf"))


def command_schedule(cfg: RunConfig, duration_s: float, segment_s: float, seed: int) -> list[tuple[float, ...]]:
    ranges = command_ranges(cfg)
    lo = np.array([ranges["lin_vel_x"][0], max(ranges["lin_vel_y"][0], -0.4), ranges["ang_vel_z"][0]])
    hi = np.array([min(ranges["lin_vel_x"][1], 0.8), min(ranges["lin_vel_y"][1], 0.4), ranges["ang_vel_z"][1]])
    rng = np.random.default_rng([seed, 4])
    n = math.ceil(duration_s / segment_s)
    return [tuple(float(v) for v in rng.uniform(lo, hi)) for _ in range(n)]


def rpy(quat_wxyz: np.ndarray) -> np.ndarray:
    """(n, 3) roll, pitch, yaw (ZYX) of (n, 4) quaternions."""
    w, x, y, z = quat_wxyz.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def compare(estimates: list[StateEstimate], truths: list[GroundTruth]) -> dict[str, Any]:
    """Figures of an estimate stream against the truth of the same ticks."""
    if len(estimates) != len(truths) or not estimates:
        raise ValueError(f"compare: expected equal, non-empty streams, got {len(estimates)} and {len(truths)}")
    ve = np.array([e.base_lin_vel_body for e in estimates])
    vt = np.array([t.base_lin_vel_body for t in truths])
    err = (rpy(np.array([e.base_quat for e in estimates])) - rpy(np.array([t.base_quat for t in truths])))
    err = (err + math.pi) % (2 * math.pi) - math.pi
    pe = np.array([e.base_pos for e in estimates])
    pt = np.array([t.base_pos for t in truths])
    distance = float(np.linalg.norm(np.diff(pt[:, :2], axis=0), axis=1).sum())
    drift = float(np.linalg.norm((pe[-1, :2] - pe[0, :2]) - (pt[-1, :2] - pt[0, :2])))
    minutes = (truths[-1].t - truths[0].t) / 60.0
    vel_rmse = np.sqrt(((ve - vt) ** 2).mean(axis=0))
    contact = np.mean([np.mean(e.foot_contact == t.foot_contact) for e, t in zip(estimates, truths, strict=True)])
    return {
        "ticks": len(estimates), "duration_s": truths[-1].t - truths[0].t, "distance_m": distance,
        "vel_rmse_x": float(vel_rmse[0]), "vel_rmse_y": float(vel_rmse[1]), "vel_rmse_z": float(vel_rmse[2]),
        "roll_rmse_deg": float(np.degrees(np.sqrt((err[:, 0] ** 2).mean()))),
        "pitch_rmse_deg": float(np.degrees(np.sqrt((err[:, 1] ** 2).mean()))),
        "yaw_drift_deg_per_min": float(abs(np.degrees(err[-1, 2] - err[0, 2])) / minutes) if minutes > 0 else 0.0,
        "position_drift_m": drift, "position_drift_pct": 100.0 * drift / distance if distance > 0 else math.nan,
        "contact_agreement": float(contact), "gated": int(sum(e.gated for e in estimates)),
        "unhealthy_ticks": int(sum(not e.healthy for e in estimates)), "rejected": int(estimates[-1].rejected),
    }


def accuracy_run(cfg: RunConfig, duration_s: float = 60.0, segment_s: float = 5.0, seed: int = 0) -> dict[str, Any]:
    """The policy walks the command schedule on the ekf estimate; figures over the walk."""
    cfg = with_ekf(cfg)
    schedule = command_schedule(cfg, duration_s, segment_s, seed)
    with DaemonSession(cfg, seed) as s:
        state = s.stack.transport.subscribe(topics.key(cfg.robot_id, "state"), StateEstimate, "all")
        s.twist(schedule[0])
        s.run(cfg.robot.stand.ramp_s + cfg.daemon.control_period_s, keep=False)
        state.take()
        s.truth.take()
        estimates, truths = [], []
        left = duration_s
        for command in schedule:
            s.twist(command)
            s.advance(min(segment_s, left))
            left -= segment_s
            estimates += state.take()
            truths += s.truth.take()
            if s.daemon.stats.fell:
                break
        out = compare(estimates, truths)
        out.update(fell=s.daemon.stats.fell, tripped=s.daemon.trip_rule, seed=seed, commands=schedule)
        return out


def walk_run(cfg: RunConfig, command: tuple[float, float, float] = (0.4, 0.0, 0.0), duration_s: float = 60.0,
             settle_s: float = 2.0, seed: int = 0) -> dict[str, Any]:
    """eval-policy's walk trial, on the ekf estimate: falls and the true mean velocity."""
    settings = EvalSettings(walk_command=command, walk_duration_s=duration_s, settle_s=settle_s, seed=seed)
    return evaluate_walk(with_ekf(cfg), settings)
