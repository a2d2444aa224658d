"""`locokit compare A.mcap B.mcap --out DIR`: two runs aligned and compared, with a report."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from deploy.commands import non_negative_float, positive_float
from deploy.compare import ALIGN_CHOICES, compare_runs
from deploy.progress import byte_bar


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit compare",
        description="Compare run B against run A (e.g. hardware against its simulated twin): align them in time, "
        "then per-joint RMSE / MAE / Pearson r / DTW, base orientation and velocity differences, stops and falls, "
        "command tracking. Writes metrics.json, joints.png, base.png and report.html to --out (docs/compare.md).",
    )
    p.add_argument("a", type=Path, help="the reference log (MCAP from `locokit run --log`)")
    p.add_argument("b", type=Path, help="the log compared against it")
    p.add_argument("--out", type=Path, required=True, help="folder for the report (created if missing)")
    p.add_argument("--align", choices=ALIGN_CHOICES, default="auto",
                   help="events: the first walk start (else attack start) in both logs; xcorr: overlap-normalised "
                   "cross-correlation of joint positions; none: the logs' own clocks; auto (default): events when "
                   "both logs have one, else xcorr; windowed: auto's shift, then re-aligned per --window-s window "
                   "(a slowly varying shift, tracked and reported: phase drift is not counted as error)")
    p.add_argument("--window-s", type=positive_float, default=2.0,
                   help="windowed: window length, s (default 2; hop half)")
    p.add_argument("--search-s", type=positive_float, default=None,
                   help="windowed: each window's shift within ± this of the previous one's, s (default: half of "
                   "A's dominant joint period, the gait's)")
    p.add_argument("--max-shift", type=non_negative_float, default=5.0,
                   help="xcorr: largest shift searched, s (default 5)")
    p.add_argument("--dtw-window", type=non_negative_float, default=0.5, help="DTW band, s (default 0.5)")
    p.add_argument("--no-plots", action="store_true", help="metrics.json only: no PNG, no report.html")
    p.add_argument("--progress", choices=("auto", "on", "off"), default="auto",
                   help="progress bars while reading (auto: when stderr is a terminal)")
    return p


def _track_line(tr: dict) -> str:
    return (f"  windowed: {tr['windows']} windows of {tr['window_s']:g} s (hop {tr['hop_s']:g} s, search "
            f"±{tr['search_s']:.3f} s), shift {tr['shift_min_s']:+.3f}..{tr['shift_max_s']:+.3f} s, drift "
            f"{tr['drift_s']:+.3f} s (stretch {tr['stretch'] * 100:+.2f} %), window r min {tr['r_min']:.3f} "
            f"median {tr['r_median']:.3f}")


def _num(v: float | None, spec: str) -> str:
    """A figure as metrics.json has it: null (or nan) is missing, shown as n/a, never as a zero."""
    return "n/a" if v is None or math.isnan(v) else format(v, spec)


def format_summary(m: dict) -> str:
    al = m["alignment"]
    how = al["base_method"] + (f" on the {al['anchor']} start" if al["anchor"] else "")
    if al.get("track"):
        how = f"windowed re-alignment from {how}"
    joints = m["joints"]
    rmse = {j: v["rmse"] for j, v in joints.items() if v["rmse"] is not None}
    worst = f"{max(rmse, key=rmse.__getitem__)} {_num(max(rmse.values()), '.4f')}" if rmse else "n/a"
    rs = [v["pearson_r"] for v in joints.values() if v["pearson_r"] is not None]
    base = m["base"]
    lines = [
        f"locokit compare: {m['a']['path']} (A) vs {m['b']['path']} (B)",
        f"  aligned by {how}: B is {al['shift_s']:+.3f} s ({al['shift_ticks']:+.2f} ticks) from A; "
        f"overlap {m['overlap']['duration_s']:.2f} s, {m['overlap']['samples']} samples",
        *([_track_line(al["track"])] if al.get("track") else []),
        f"  joints: mean RMSE {_num(sum(rmse.values()) / len(rmse) if rmse else None, '.4f')} rad "
        f"(worst {worst}), min r {_num(min(rs) if rs else None, '.4f')}, "
        f"DTW all joints {_num(m['joints_dtw'], '.4f')} rad",
        f"  base: orientation diff RMS {_num(base['orientation_diff_deg']['rms'], '.3f')} deg "
        f"(max {_num(base['orientation_diff_deg']['max'], '.3f')}), tilt diff RMS "
        f"{_num(base['tilt_diff_deg']['rms'], '.3f')} deg; lin vel RMSE "
        + " ".join(f"{k} {_num(v, '.3f')}" for k, v in base["lin_vel_body_rmse_mps"].items()) + " m/s",
    ]
    for k in ("a", "b"):
        trip, fall = m["stop"][k]["trip"], m["stop"][k]["fall"]
        stop = (f"stop ({trip['rule']}) at {trip['time_s']:+.2f} s, roll rate {_num(trip['roll_rate_rad_s'], '+.2f')} "
                "rad/s" if trip else "no stop")
        stop += f"; fall ({fall['rule']}) at {fall['time_s']:+.2f} s" if fall else "; no fall"
        tr = (m["tracking"][k] or {}).get("rmse")
        track = ("tracking RMSE " + " ".join(f"{c} {_num(v, '.3f')}" for c, v in tr.items())) if tr else "no tracking"
        lines.append(f"  {k.upper()}: {stop}; {track}")
        if not m[k]["complete"]:
            lines.append(f"  {k.upper()}: read up to its cut: {m[k]['stop_reason']}")
        lines += [f"  {k.upper()}: {d}" for d in m[k]["damage"]]
    if "report" in m:
        lines.append(f"  report: {Path(m['out']) / m['report']}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    enabled = {"auto": None, "on": True, "off": False}[args.progress]
    with byte_bar(f"reading {args.a.name}", enabled=enabled) as pa, byte_bar(f"reading {args.b.name}",
                                                                             enabled=enabled) as pb:
        metrics = compare_runs(args.a, args.b, args.out, align=args.align, max_shift_s=args.max_shift,
                               dtw_window_s=args.dtw_window, window_s=args.window_s, search_s=args.search_s,
                               plots=not args.no_plots, progress=(pa, pb))
    print(format_summary(metrics | {"out": str(args.out)}))
    return 0
