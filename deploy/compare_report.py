"""The comparison's files: overlay plots (PNG, matplotlib Agg) and a self-contained report.html.

The report links its images by relative path and carries no script, so the folder can be
copied anywhere and opened offline.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: no display, and the same output on any machine
import matplotlib.pyplot as plt
import numpy as np

BASE_CHANNELS = (("roll", "deg"), ("pitch", "deg"), ("yaw", "deg"), ("vx", "m/s"), ("vy", "m/s"), ("wz", "rad/s"))


def _grid_figure(t: np.ndarray, a: np.ndarray, b: np.ndarray, titles: list[str], unit: list[str],
                 labels: tuple[str, str], path: Path, ncols: int = 3) -> Path:
    n = len(titles)
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 2.4 * nrows), sharex=True, squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= n:
            ax.set_visible(False)
            continue
        ax.plot(t, a[:, k], lw=0.8, label=labels[0])
        ax.plot(t, b[:, k], lw=0.8, ls="--", label=labels[1])
        ax.set_title(titles[k], fontsize=9)
        ax.set_ylabel(unit[k], fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time from the alignment point (s)", fontsize=8)
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_joints(out_dir: Path, t_rel: np.ndarray, joints: list[str], qa: np.ndarray, qb: np.ndarray,
                labels: tuple[str, str]) -> Path:
    """joints.png: q per joint (rad), A over B."""
    return _grid_figure(t_rel, qa, qb, joints, ["rad"] * len(joints), labels, out_dir / "joints.png")


def plot_base(out_dir: Path, t_rel: np.ndarray, base_a: np.ndarray, base_b: np.ndarray,
              labels: tuple[str, str]) -> Path:
    """base.png: roll, pitch, yaw (deg), vx, vy (m/s), wz (rad/s) of the estimate, columns in BASE_CHANNELS order."""
    return _grid_figure(t_rel, base_a, base_b, [c for c, _ in BASE_CHANNELS], [u for _, u in BASE_CHANNELS], labels,
                        out_dir / "base.png")


def plot_lag(out_dir: Path, t_rel: np.ndarray, shift_s: np.ndarray, r: np.ndarray) -> Path:
    """lag.png: the windowed alignment's shift of B against A (ms) and each window's pooled r, over time."""
    fig, (ax, ax_r) = plt.subplots(2, 1, figsize=(8.0, 4.0), sharex=True)
    ax.plot(t_rel, shift_s * 1e3, marker=".", lw=0.8)
    ax.set_ylabel("shift B−A (ms)", fontsize=8)
    ax.set_title("windowed alignment: the tracked shift (phase drift removed from the metrics)", fontsize=9)
    ax_r.plot(t_rel, r, marker=".", lw=0.8, color="C1")
    ax_r.set_ylabel("window r", fontsize=8)
    ax_r.set_xlabel("time from the alignment point (s)", fontsize=8)
    for x in (ax, ax_r):
        x.tick_params(labelsize=7)
        x.grid(alpha=0.3)
    fig.tight_layout()
    path = out_dir / "lag.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _track_html(tr: dict[str, Any]) -> str:
    return ("<p><b>Windowed re-alignment.</b> The metrics below are on B re-aligned window by window: a shift "
            "tracked along the run, so phase drift between the runs is not counted as error. What was removed is "
            "the track itself:</p>"
            + _table([[tr["windows"], tr["window_s"], tr["hop_s"], tr["search_s"], tr["gait_period_s"],
                       tr["shift_min_s"], tr["shift_max_s"], tr["drift_s"], tr["stretch"] * 100, tr["r_min"],
                       tr["r_median"]]],
                     ["windows", "window (s)", "hop (s)", "search ± (s)", "gait period (s)", "shift min (s)",
                      "shift max (s)", "drift last−first (s)", "stretch (%)", "r min", "r median"]))


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def _table(rows: list[list[Any]], head: list[str]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


_CSS = ("body{font-family:sans-serif;margin:1.5em;max-width:1400px}"
        "table{border-collapse:collapse;margin:.5em 0 1.5em}"
        "td,th{border:1px solid #ccc;padding:.2em .6em;text-align:right} th{background:#eee}"
        "td:first-child{text-align:left} img{max-width:100%;border:1px solid #ddd}"
        "code{background:#f4f4f4;padding:0 .2em}")


def write_html(out_dir: Path, m: dict[str, Any], images: list[Path]) -> Path:
    al, ov = m["alignment"], m["overlap"]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>locokit compare</title><style>{_CSS}</style>"
             "</head><body><h1>locokit compare</h1>",
             _table([[k, m[k]["path"], m[k]["duration_s"], m[k]["complete"]] for k in ("a", "b")],
                    ["run", "log", "duration (s)", "file complete"]),
             "<h2>Alignment</h2>",
             _table([[al["method"] + (f" on {al['base_method']}" if al["track"] else "")
                      + (f" ({al['anchor']})" if al["anchor"] else ""), al["shift_s"], al["shift_ticks"],
                      al["score"], al["detail"]]], ["method", "shift B−A (s)", "shift (ticks)", "xcorr r", "detail"]),
             _track_html(al["track"]) if al.get("track") else "",
             f"<p>Overlap {ov['duration_s']:.2f} s, {ov['samples']} samples.</p>",
             "<h2>Joints (position)</h2>",
             _table([[j, v["rmse"], v["mae"], v["max_abs"], v["pearson_r"], v["dtw"], v["dtw_rms"]]
                     for j, v in m["joints"].items()],
                    ["joint", "RMSE (rad)", "MAE (rad)", "max |Δ| (rad)", "Pearson r", "DTW (rad)", "DTW / √n (rad)"]),
             f"<p>All joints together: DTW {_fmt(m['joints_dtw'])} rad.</p>"]
    base = m["base"]
    lin, ang = base["lin_vel_body_rmse_mps"], base["ang_vel_body_rmse_rad_s"]
    parts += ["<h2>Base (estimate)</h2>",
              _table([["orientation difference (deg)", base["orientation_diff_deg"]["rms"],
                       base["orientation_diff_deg"]["max"]],
                      ["tilt difference, roll and pitch only (deg)", base["tilt_diff_deg"]["rms"],
                       base["tilt_diff_deg"]["max"]]], ["", "RMS", "max"]),
              _table([["lin vel body (m/s)", lin["x"], lin["y"], lin["z"]],
                      ["ang vel body (rad/s)", ang["x"], ang["y"], ang["z"]]], ["RMSE", "x", "y", "z"]),
              "<h2>Stops, falls and command tracking</h2>"]
    rows = []
    for k in ("a", "b"):
        s, tr = m["stop"][k], m["tracking"][k]
        trip, fall = s["trip"], s["fall"]
        rmse = (tr or {}).get("rmse") or {}
        rows.append([k, f"{trip['rule']} at {trip['time_s']:.2f} s" if trip else None,
                     trip["roll_rate_rad_s"] if trip else None,
                     f"{fall['rule']} at {fall['time_s']:.2f} s" if fall else None,
                     rmse.get("vx_mps"), rmse.get("vy_mps"), rmse.get("wz_rad_s")])
    parts.append(_table(rows, ["run", "stop (trip)", "roll rate at stop (rad/s)", "fall", "tracking RMSE vx (m/s)",
                               "vy (m/s)", "wz (rad/s)"]))
    parts.append("<h2>Events</h2>")
    parts.append(_table([[k, e["t_s"], e["kind"], e["rule"], e["detail"]] for k in ("a", "b") for e in m["events"][k]],
                        ["run", "log time (s)", "kind", "rule", "detail"]))
    parts.append("<h2>Plots</h2>")
    for img in images:
        rel = img.relative_to(out_dir).as_posix()
        parts.append(f"<h3>{html.escape(img.stem)}</h3><img src='{html.escape(rel)}' alt='{html.escape(img.stem)}'>")
    parts.append("<p>All figures in <code>metrics.json</code>.</p></body></html>")
    path = out_dir / "report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
