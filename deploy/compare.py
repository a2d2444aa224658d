"""`compare_runs`: two logs aligned in time, their differences, and a report folder.

Read both logs -> align (deploy.compare_align; windowed: then track a slowly varying shift,
deploy.compare_track) -> put B on A's samples over the overlap -> metrics (deploy.compare_metrics)
-> metrics.json, plots, report.html (deploy.compare_report).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from bus.errors import ConfigError
from deploy.compare_align import METHODS, Alignment, align_runs, sample_at
from deploy.compare_metrics import (
    base_metrics,
    continuous_quat,
    empty_base,
    euler_zyx,
    joint_metrics,
    joints_dtw,
    stop_metrics,
    tracking_metrics,
)
from deploy.compare_report import plot_base, plot_joints, plot_lag, write_html
from deploy.compare_track import LagTrack, track_lag
from deploy.log_reader import RunLog, Series, read_run
from deploy.mcap_scan import ProgressFn

STATE_FIELDS = ("base_quat", "base_lin_vel_body", "base_ang_vel_body")
ALIGN_CHOICES = (*METHODS, "windowed")  # windowed: auto's shift, then a slowly varying one tracked (compare_track)

ShiftFn = Callable[[np.ndarray], np.ndarray]  # A's times -> B's time minus A's, s


def _overlap(a: Series, b: Series, shift: ShiftFn) -> np.ndarray:
    """Indices of A's samples whose time, shifted onto B's clock, lies within B's samples."""
    t = a.t_s + shift(a.t_s)
    eps = 1e-9  # log times are whole ns, rounded from the clock's float seconds
    return np.flatnonzero((t >= b.t_s[0] - eps) & (t <= b.t_s[-1] + eps))


def _on_a(a: Series, b: Series, fields: tuple[str, ...], shift: ShiftFn, period: float,
          cols_b: list[int] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A's samples over the overlap and B's values at the same moments (A's times + shift)."""
    idx = _overlap(a, b, shift)
    if len(idx) < 2:
        at = shift(a.t_s[:1])[0]
        raise ConfigError(f"the runs do not overlap after aligning (shift {at:+.3f} s): A spans "
                          f"{a.t_s[0]:.2f}..{a.t_s[-1]:.2f} s, B {b.t_s[0]:.2f}..{b.t_s[-1]:.2f} s")
    t_b = np.clip(a.t_s[idx] + shift(a.t_s[idx]), b.t_s[0], b.t_s[-1])
    va = {f: a[f][idx] for f in fields}
    vb = {}
    for f in fields:
        src = b[f] if cols_b is None else b[f][:, cols_b]
        vb[f] = sample_at(b.t_s, continuous_quat(src) if f == "base_quat" else src, t_b, period)
    return a.t_s[idx], va, vb


def _check_out_dir(out: Path) -> None:
    """The report folder, or the nearest of its parents that exists, must be a folder."""
    for p in (out, *out.parents):
        if p.exists():
            if not p.is_dir():
                raise ConfigError(f"--out {out}: expected a folder for the report (created if missing), got "
                                  f"{'a file' if p == out else f'{p}, a file, in its path'}")
            return


def _base_channels(s: dict[str, np.ndarray]) -> np.ndarray:
    rpy = np.degrees(euler_zyx(s["base_quat"]))
    return np.column_stack([rpy, s["base_lin_vel_body"][:, :2], s["base_ang_vel_body"][:, 2]])


def _run_info(run: RunLog) -> dict[str, Any]:
    s = run.topic("sensors")
    return {"path": str(run.path), "robot_id": run.robot_id, "duration_s": float(s.t_s[-1] - s.t_s[0]),
            "sensor_frames": len(s), "complete": run.end.complete, "stop_reason": run.end.stop_reason,
            "damage": run.damage(),
            "seed": run.metadata.get("seed"), "policy_sha256": run.metadata.get("policy_sha256")}


def _events(run: RunLog) -> list[dict[str, Any]]:
    return [{"t_s": e.t_s, "kind": e.event.kind, "rule": e.event.rule, "detail": e.event.detail} for e in run.events]


def _alignment_dict(al: Alignment, track: LagTrack | None) -> dict[str, Any]:
    """The global alignment; with a track, method "windowed", base_method the global one it started from."""
    return {"method": "windowed" if track else al.method, "base_method": al.method, "anchor": al.anchor,
            "shift_s": al.shift_s, "shift_ticks": al.shift_ticks, "period_s": al.period_s,
            "anchor_a_s": al.anchor_a_s, "anchor_b_s": al.anchor_a_s + al.shift_s, "score": al.score,
            "detail": al.detail, "track": track.summary() if track else None}


def compare_runs(a_path: Path | str, b_path: Path | str, out_dir: Path | str, *, align: str = "auto",
                 max_shift_s: float = 5.0, dtw_window_s: float = 0.5, window_s: float = 2.0,
                 search_s: float | None = None, plots: bool = True,
                 progress: tuple[ProgressFn | None, ProgressFn | None] = (None, None)) -> dict[str, Any]:
    """Compare log B against log A; writes metrics.json (and the plots and report.html) to out_dir.

    align: auto (a walk or attack start both logs have, else xcorr), events, xcorr, none, or windowed
    (auto's shift, then a lag tracked per `window_s` window within ± `search_s` of the previous
    window's, default half the gait period: deploy.compare_track). max_shift_s bounds the xcorr
    search; dtw_window_s is DTW's band. Returns the metrics dict.
    """
    if align not in ALIGN_CHOICES:
        raise ConfigError(f"align: expected one of {list(ALIGN_CHOICES)}, got {align!r}")
    out = Path(out_dir)
    _check_out_dir(out)   # before reading: two 10-minute logs take seconds to read
    a = read_run(a_path, progress=progress[0])
    b = read_run(b_path, progress=progress[1])
    for run in (a, b):
        run.topic("sensors")   # a log without frames is refused as such, not as one without joints in common
    al = align_runs(a, b, "auto" if align == "windowed" else align, max_shift_s=max_shift_s)
    track = track_lag(a, b, al, window_s=window_s, search_s=search_s) if align == "windowed" else None
    shift: ShiftFn = track.at if track else (lambda t: np.full(np.shape(t), al.shift_s))
    names = [j for j in a.joint_names if j in b.joint_names]
    if not names:
        raise ConfigError(f"{a.path} and {b.path}: expected joints in common, got {list(a.joint_names)} "
                          f"and {list(b.joint_names)}")
    cols_a = [a.joint_names.index(j) for j in names]
    cols_b = [b.joint_names.index(j) for j in names]
    t, ja, jb = _on_a(a.topic("sensors"), b.topic("sensors"), ("q",), shift, al.period_s, cols_b)
    qa, qb = ja["q"][:, cols_a], jb["q"]
    window = max(1, round(dtw_window_s / al.period_s))
    # Without a state estimate in both, the base figures are null; the joints still compare.
    has_state = all(len(run.series.get("state", ())) for run in (a, b))
    if has_state:
        ts, sa, sb = _on_a(a.topic("state"), b.topic("state"), STATE_FIELDS, shift, al.period_s)
    metrics: dict[str, Any] = {
        "a": _run_info(a), "b": _run_info(b), "alignment": _alignment_dict(al, track),
        "overlap": {"start_s": float(t[0]), "end_s": float(t[-1]), "duration_s": float(t[-1] - t[0]),
                    "samples": len(t)},
        "joints_only_in_a": [j for j in a.joint_names if j not in names],
        "joints_only_in_b": [j for j in b.joint_names if j not in names],
        "joints": joint_metrics(qa, qb, names, window),
        "joints_dtw": joints_dtw(qa, qb, window),
        "dtw_window_samples": window,
        "base": base_metrics(sa, sb) if has_state else empty_base(),
        "stop": {"a": stop_metrics(a, al.anchor_a_s), "b": stop_metrics(b, al.anchor_a_s + al.shift_s)},
        "tracking": {"a": tracking_metrics(a), "b": tracking_metrics(b)},
        "events": {"a": _events(a), "b": _events(b)},
    }
    stops = [metrics["stop"][k]["trip"] for k in ("a", "b")]
    metrics["stop"]["difference_s"] = stops[1]["time_s"] - stops[0]["time_s"] if all(stops) else None
    out.mkdir(parents=True, exist_ok=True)
    images: list[Path] = []
    if plots:
        labels = (f"A {a.path.name}", f"B {b.path.name}")
        images = [plot_joints(out, t - al.anchor_a_s, names, qa, qb, labels)]
        if has_state:
            images.append(plot_base(out, ts - al.anchor_a_s, _base_channels(sa), _base_channels(sb), labels))
        if track:
            images.append(plot_lag(out, track.t_s - al.anchor_a_s, track.shift_s, track.r))
        metrics["plots"] = [p.name for p in images]
        metrics["report"] = "report.html"
    (out / "metrics.json").write_bytes(orjson.dumps(metrics, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY))
    if plots:
        write_html(out, metrics, images)
    return metrics
