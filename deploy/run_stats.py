"""What a run did, accumulated tick by tick and summarised for `--summary-json`."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from bus.messages import Event, GroundTruth
from bus.quaternion import tilt_rad


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:  # None, not NaN: the summary must stay valid JSON
        return {"p50": None, "p99": None, "max": None}
    arr = np.asarray(values)
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)), "max": float(arr.max())}


def bridge_timing(bridge: object) -> dict[str, dict[str, float]] | None:
    """p50/p99/max in ms of a bridge's own timing samples (the CAN bridge's `timing_samples()`), or None for a
    bridge that keeps none."""
    samples = getattr(bridge, "timing_samples", None)
    if samples is None:
        return None
    return {name: _percentiles([v * 1e3 for v in values]) for name, values in samples().items()}


class RunStats:
    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.events: list[Event] = []
        self.missed = 0
        self._starts: list[float] = []
        self._compute_s: list[float] = []
        self._walk_vel: list[np.ndarray] = []
        self._all_vel: list[np.ndarray] = []
        self._stand_z: list[float] = []
        self._z: list[float] = []
        self.fell = False
        self.fall_time_s: float | None = None        # on the sim's clock (truth.t)
        self.fall_daemon_time_s: float | None = None  # on the daemon's clock, the events': in real time they differ
        self.fall_rule = ""
        self.fall_ang_vel_body: np.ndarray | None = None   # the base rate at the fall (ground truth)
        self.interrupted = False

    def record_timing(self, started: float, compute_s: float, missed: int) -> None:
        self._starts.append(started)
        self._compute_s.append(compute_s)
        self.missed += missed

    def last_timing(self) -> dict[str, float]:
        if len(self._starts) < 2:
            return {"rate_hz": 0.0, "period_error_ms": 0.0, "compute_ms": 0.0}
        period = self._starts[-1] - self._starts[-2]
        return {
            "rate_hz": 1.0 / period if period > 0 else 0.0,
            "period_error_ms": abs(period - self.period_s) * 1e3,
            "compute_ms": self._compute_s[-1] * 1e3,
        }

    def record_event(self, event: Event) -> None:
        self.events.append(event)

    def record_truth(
        self, truth: GroundTruth, t: float, mode: str, stand_settled: bool, fall_tilt_rad: float
    ) -> tuple[str, float, float] | None:
        """Accumulate base height and velocity (`t`: the daemon's clock); returns (rule, value, threshold) at the
        first fall."""
        z = float(truth.base_pos[2])
        self._z.append(z)
        self._all_vel.append(truth.base_lin_vel_body)
        if mode == "walk":
            self._walk_vel.append(truth.base_lin_vel_body)
        if stand_settled:
            self._stand_z.append(z)
        tilt = tilt_rad(truth.base_quat)
        if self.fell:
            return None
        if truth.base_contact:
            fall = ("base_contact", 1.0, 0.0)
        elif tilt > fall_tilt_rad:
            fall = ("tilt", tilt, fall_tilt_rad)
        else:
            return None
        self.fell, self.fall_rule = True, fall[0]
        self.fall_time_s, self.fall_daemon_time_s = truth.t, t
        self.fall_ang_vel_body = truth.base_ang_vel_body.copy()
        return fall

    def summary(self, *, ticks: int, sim_time_s: float, wall_time_s: float) -> dict[str, Any]:
        periods = np.diff(np.asarray(self._starts)) if len(self._starts) > 1 else np.zeros(0)
        vel = self._walk_vel or self._all_vel
        stand = np.asarray(self._stand_z)
        standing = float(np.median(stand)) if stand.size else None
        return {
            "ticks": ticks,
            "sim_time_s": sim_time_s,
            "wall_time_s": wall_time_s,
            "real_time_factor": sim_time_s / wall_time_s if wall_time_s > 0 else None,
            "interrupted": self.interrupted,
            "fell": self.fell,
            "fall_time_s": self.fall_time_s,
            "fall_daemon_time_s": self.fall_daemon_time_s,
            "fall_rule": self.fall_rule,
            "mean_base_velocity": np.mean(vel, axis=0).tolist() if vel else None,
            "mean_base_velocity_frame": "body, over walk ticks" if self._walk_vel else "body, over all ticks",
            "base_height_m": {
                "min": min(self._z) if self._z else None,
                "max": max(self._z) if self._z else None,
                "standing": standing,
                "stand_max_deviation": float(np.max(np.abs(stand - standing))) if stand.size else None,
                "stand_samples": int(stand.size),
            },
            "timing": {
                "period_error_ms": _percentiles((np.abs(periods - self.period_s) * 1e3).tolist()),
                "compute_ms": _percentiles([c * 1e3 for c in self._compute_s]),
                "missed_deadlines": self.missed,
            },
            "events": [dataclasses.asdict(e) for e in self.events],
        }
