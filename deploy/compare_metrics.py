"""The numbers of a comparison: joint errors, base differences, stops and falls, command tracking.

Pure functions of arrays (and of a RunLog for the per-run figures): no files, no plots.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from dtaidistance import dtw, dtw_ndim

from deploy.log_reader import RunLog

MOVING_STD = 1e-9  # below this a joint does not move in the overlap and Pearson r is undefined


def _f(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


# numpy's nan-aware reductions warn on an all-nan slice (on stderr, every run): a figure with no finite
# samples is None here instead, which is what metrics.json documents.

def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return _f(np.sqrt(np.mean(x * x))) if len(x) else None


def _max(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return _f(np.max(x)) if len(x) else None


def _mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return _f(np.mean(x)) if len(x) else None


def joint_metrics(qa: np.ndarray, qb: np.ndarray, names: list[str], dtw_window: int) -> dict[str, dict[str, Any]]:
    """Per joint (columns of qa, qb, both (n, j) rad on one time base): RMSE, MAE, Pearson r, DTW.

    `dtw` is dtaidistance's distance (square root of the summed squared differences along the
    warping path, rad) within ±dtw_window samples; `dtw_rms` divides it by sqrt(n), on the
    scale of the RMSE. r is None for a joint that does not move in one of the runs.
    """
    out: dict[str, dict[str, Any]] = {}
    for k, name in enumerate(names):
        a, b = np.ascontiguousarray(qa[:, k], dtype=np.double), np.ascontiguousarray(qb[:, k], dtype=np.double)
        ok = np.isfinite(a) & np.isfinite(b)
        a, b = a[ok], b[ok]
        d = a - b
        moving = len(a) > 1 and a.std() > MOVING_STD and b.std() > MOVING_STD
        same = np.array_equal(a, b)  # r is 1 by definition; corrcoef may round it to 0.9999999999999999
        dist = dtw.distance_fast(a, b, window=dtw_window, use_pruning=False) if len(a) else float("nan")
        out[name] = {
            "rmse": _f(np.sqrt(np.mean(d * d))) if len(d) else None,
            "mae": _f(np.mean(np.abs(d))) if len(d) else None,
            "max_abs": _f(np.max(np.abs(d))) if len(d) else None,
            "pearson_r": (1.0 if same else _f(np.corrcoef(a, b)[0, 1])) if moving else None,
            "dtw": _f(dist),
            "dtw_rms": _f(dist / np.sqrt(len(a))) if len(a) else None,
            "samples": len(a),
        }
    return out


def joints_dtw(qa: np.ndarray, qb: np.ndarray, dtw_window: int) -> float | None:
    """DTW of all joints together (one warping path for the whole pose), rad."""
    ok = np.isfinite(qa).all(axis=1) & np.isfinite(qb).all(axis=1)
    a, b = np.ascontiguousarray(qa[ok], dtype=np.double), np.ascontiguousarray(qb[ok], dtype=np.double)
    return _f(dtw_ndim.distance_fast(a, b, window=dtw_window)) if len(a) else None


def quat_angle_rad(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angle of the rotation between orientations (w, x, y, z), rad; exact at zero, unlike acos(|dot|)."""
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero quaternion gives nan, skipped by the caller
        qa = qa / np.linalg.norm(qa, axis=1, keepdims=True)
        qb = qb / np.linalg.norm(qb, axis=1, keepdims=True)
    w = np.sum(qa * qb, axis=1)  # real part of conj(qa) * qb
    aw, av = qa[:, :1], -qa[:, 1:]
    bw, bv = qb[:, :1], qb[:, 1:]
    v = aw * bv + bw * av + np.cross(av, bv)
    return 2.0 * np.arctan2(np.linalg.norm(v, axis=1), np.abs(w))


def continuous_quat(q: np.ndarray) -> np.ndarray:
    """q and -q are one orientation: flip signs so consecutive samples agree, and interpolating between them works."""
    flips = np.sign(np.sum(q[1:] * q[:-1], axis=1))
    flips[flips == 0] = 1.0
    return q * np.concatenate([[1.0], np.cumprod(flips)])[:, None]


def gravity_body(q: np.ndarray) -> np.ndarray:
    """World z expressed in the base frame (R^T e_z) for (w, x, y, z) quaternions: independent of yaw."""
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero quaternion gives nan, skipped by the caller
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = (q[:, i] for i in range(4))
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)


def euler_zyx(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) of (w, x, y, z) quaternions, rad; yaw unwrapped along the series."""
    w, x, y, z = (q[:, i] for i in range(4))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    if np.isfinite(yaw).all():
        yaw = np.unwrap(yaw)
    return np.stack([roll, pitch, yaw], axis=1)


def _rmse(d: np.ndarray) -> list[float | None]:
    return [_rms(d[:, i]) for i in range(d.shape[1])]


def empty_base() -> dict[str, Any]:
    """base_metrics' figures, all None: what a comparison gives when a log has no state estimate."""
    return {"orientation_diff_deg": {"rms": None, "max": None}, "tilt_diff_deg": {"rms": None, "max": None},
            "lin_vel_body_rmse_mps": dict.fromkeys("xyz"), "ang_vel_body_rmse_rad_s": dict.fromkeys("xyz")}


def base_metrics(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, Any]:
    """Orientation and velocity differences of the estimated base state (`state` topic) on one time base."""
    angle = np.degrees(quat_angle_rad(a["base_quat"], b["base_quat"]))
    # Tilt alone (the policy's projected gravity): yaw drifts apart between runs while roll and pitch agree.
    ga, gb = gravity_body(a["base_quat"]), gravity_body(b["base_quat"])
    tilt = np.degrees(np.arctan2(np.linalg.norm(np.cross(ga, gb), axis=1), np.sum(ga * gb, axis=1)))
    return {
        "orientation_diff_deg": {"rms": _rms(angle), "max": _max(angle)},
        "tilt_diff_deg": {"rms": _rms(tilt), "max": _max(tilt)},
        "lin_vel_body_rmse_mps": dict(zip("xyz", _rmse(a["base_lin_vel_body"] - b["base_lin_vel_body"]),
                                          strict=True)),
        "ang_vel_body_rmse_rad_s": dict(zip("xyz", _rmse(a["base_ang_vel_body"] - b["base_ang_vel_body"]),
                                            strict=True)),
    }


def nearest(t_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Index of the sample of t_src nearest each query time.

    Topics are matched by time, not by `tick`: a sensor frame (and the estimate built on it)
    carries the bridge's tick, status and events the daemon's.
    """
    right = np.clip(np.searchsorted(t_src, t_query), 1, max(1, len(t_src) - 1))
    left = right - 1
    if len(t_src) == 1:
        return np.zeros(len(t_query), dtype=np.int64)
    return np.where(np.abs(t_src[right] - t_query) < np.abs(t_query - t_src[left]), right, left)


def stop_metrics(run: RunLog, anchor_s: float) -> dict[str, Any]:
    """The first trip (the watchdog's stop) and the first fall after the alignment point.

    Each: the rule, its time from the alignment point, and the roll rate (base_ang_vel_body x,
    rad/s, from the estimate) at that tick; None where the run has none.
    """
    out: dict[str, Any] = {}
    for kind in ("trip", "fall"):
        hit = next((e for e in run.events if e.event.kind == kind and e.t_s >= anchor_s), None)
        if hit is None:
            out[kind] = None
            continue
        state = run.series.get("state")
        roll_rate = None
        if state is not None and len(state):
            i = nearest(state.t_s, np.array([hit.t_s]))[0]
            roll_rate = _f(state["base_ang_vel_body"][i, 0])
        out[kind] = {"rule": hit.event.rule, "time_s": hit.t_s - anchor_s, "tick": hit.event.tick,  # the daemon's tick
                     "roll_rate_rad_s": roll_rate, "detail": hit.event.detail}
    return out


def _commands(run: RunLog, t_s: np.ndarray) -> np.ndarray | None:
    """The operator's twist (vx, vy, wz) held at each time: the twist topic, else the run's constant --twist."""
    twist = run.series.get("twist")
    start = run.metadata.get("twist")
    if (twist is None or len(twist) == 0) and start is None:
        return None
    held = np.tile(np.asarray(start if start is not None else [np.nan] * 3, dtype=np.float64), (len(t_s), 1))
    if twist is not None and len(twist):
        i = np.searchsorted(twist.t_s, t_s, side="right") - 1
        has = i >= 0
        held[has] = np.stack([twist["vx"], twist["vy"], twist["wz"]], axis=1)[i[has]]
    return held


def _walk_and_command(run: RunLog, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Per estimate sample: in walk?, the command (vx, vy, wz), and where the command came from."""
    ticks = run.series.get("tick")
    if ticks is not None and len(ticks):  # the daemon's own record: the command the policy was given
        i = nearest(ticks.t_s, t_s)
        return ticks["mode"][i] == "walk", ticks["command"][i], "tick records (after the policy's command ranges)"
    status = run.series.get("status")
    if status is None or len(status) == 0:
        return np.zeros(len(t_s), dtype=bool), None, "no status or tick records"
    walk = status["mode"][nearest(status.t_s, t_s)] == "walk"
    return walk, _commands(run, t_s), "the operator's twist (the policy's command ranges are not in the log)"


def tracking_metrics(run: RunLog) -> dict[str, Any] | None:
    """RMSE of (vx, vy, wz) commanded against the estimate's body velocity and yaw rate, over walk ticks.

    The command is the one the policy was given when the log has the daemon's tick records;
    older logs have only the operator's twist, which the daemon clips to the policy's command
    ranges, so there a command outside the ranges counts as tracking error (`command_source` says which).
    """
    state = run.series.get("state")
    if state is None or len(state) == 0:
        return None
    walk, cmd, source = _walk_and_command(run, state.t_s)
    if not walk.any() or cmd is None:
        return {"walk_samples": int(walk.sum()), "rmse": None, "command_source": source}
    cmd = cmd[walk]
    measured = np.stack([state["base_lin_vel_body"][walk, 0], state["base_lin_vel_body"][walk, 1],
                         state["base_ang_vel_body"][walk, 2]], axis=1)
    names = ("vx_mps", "vy_mps", "wz_rad_s")
    return {"walk_samples": int(walk.sum()), "rmse": dict(zip(names, _rmse(cmd - measured), strict=True)),
            "mean_command": dict(zip(names, (_mean(cmd[:, i]) for i in range(3)), strict=True)),
            "command_source": source}
