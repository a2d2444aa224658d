"""Logging cost: a lockstep run with `--log` against the same run without, in one process.

The A1 walks its policy on the ekf for `--duration` simulated seconds (10 minutes by default)
with the MCAP logger (every bus message, the per-tick TickRecord, the Foxglove channels, zstd
chunks, the crash-safety flushes), bracketed by two runs of half that length without a log, one
before and one after: together they are the baseline, so a machine that speeds up or slows down
during the runs biases neither side. Figures: wall time per tick of
each, the difference (the logger's cost per tick; target <= 100 µs), and whether every tick's
records are in the file (sensors, state, joint_command, status, tick: one each per tick).

Two costs are printed: the work logging adds to the tick itself (time inside the bus's publish:
encoding what nobody else listened to, plus the tap that hands it to the writer), measured
directly; and the difference in loop wall time, which also carries what encoding does to the
tick's cache (the same messages encode twice as fast back to back) and the run-to-run noise.

    .venv/bin/python bench/logging_overhead.py [--duration 600]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mcap.reader import make_reader  # noqa: E402

import bus.inproc  # noqa: E402
from deploy.config import load_run_config  # noqa: E402
from deploy.runner import run_daemon  # noqa: E402

PER_TICK = ("sensors", "state", "joint_command", "status", "tick", "foxglove/tf", "foxglove/joint_states")


PUBLISH_S = [0.0]


def _timed_publish(publish):
    def wrapper(self, bus_key, msg):
        t0 = time.perf_counter()
        publish(self, bus_key, msg)
        PUBLISH_S[0] += time.perf_counter() - t0
    return wrapper


def timed(cfg, duration_s: float, log_path: Path | None) -> tuple[float, dict]:
    """The tick loop's wall time (start-up and closing excluded: the writer starts before the run)."""
    PUBLISH_S[0] = 0.0
    summary = run_daemon(cfg, lockstep=True, duration_s=duration_s, twist=(0.4, 0.0, 0.0), log_path=log_path)
    summary["publish_s"] = PUBLISH_S[0]
    return summary["wall_time_s"], summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds per run (default 600)")
    args = ap.parse_args()
    bus.inproc.InProcessTransport.publish = _timed_publish(bus.inproc.InProcessTransport.publish)
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    timed(cfg, 2.0, None)  # warm-up: imports, model build, policy load
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        before_s, before = timed(cfg, args.duration / 2, None)
        log_s, logged = timed(cfg, args.duration, path)
        after_s, after = timed(cfg, args.duration / 2, None)
        size_mb = path.stat().st_size / 1e6
        with path.open("rb") as fh:
            summary = make_reader(fh).get_summary()
    counts = {c.topic.split("/", 2)[2]: summary.statistics.channel_message_counts[i]
              for i, c in summary.channels.items()}
    ticks = logged["ticks"]
    bare = {"ticks": before["ticks"] + after["ticks"], "publish_s": before["publish_s"] + after["publish_s"]}
    bare_s = before_s + after_s
    bare_us, log_us = bare_s / bare["ticks"] * 1e6, log_s / ticks * 1e6
    print(f"without log                      {bare_us:8.1f} µs/tick  ({bare['ticks']} ticks, {bare_s:.1f} s; "
          f"before {before_s / before['ticks'] * 1e6:.1f}, after {after_s / after['ticks'] * 1e6:.1f})")
    print(f"with log                         {log_us:8.1f} µs/tick  ({ticks} ticks, {log_s:.1f} s, {size_mb:.1f} MB)")
    pub_bare, pub_log = bare["publish_s"] / bare["ticks"] * 1e6, logged["publish_s"] / ticks * 1e6
    print(f"added to the tick's own work     {pub_log - pub_bare:8.1f} µs/tick  (in publish: {pub_log:.1f} with, "
          f"{pub_bare:.1f} without; of it the tap {logged['log_write_s'] / ticks * 1e6:.1f}; target <= 100)")
    print(f"loop wall time difference        {log_us - bare_us:8.1f} µs/tick  "
          f"(ratio with / without {log_us / bare_us:.3f})")
    missing = {t: ticks - counts.get(t, 0) for t in PER_TICK if counts.get(t, 0) != ticks}
    print(f"per-tick records in the file     {'all ' + str(ticks) if not missing else 'MISSING ' + str(missing)}")


if __name__ == "__main__":
    main()
