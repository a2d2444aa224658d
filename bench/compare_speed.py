"""Time to compare two 10-minute logs, against the time to only read them. Target: compare <= 10 s.

The logs are real lockstep runs of the A1 walking (seeds 0 and 1, 30 000 ticks each, everything
the recorder writes: ~62 MB and 240 000 messages a file), built once into --logs and reused. Figures:
reading both logs (the baseline), the whole comparison (read, align, metrics, plots, report),
and the comparison without plots; each p50 and p99 over --repeat runs after one warm-up.

    .venv/bin/python bench/compare_speed.py [--duration 600] [--repeat 3] [--logs DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.compare import compare_runs  # noqa: E402
from deploy.config import load_run_config  # noqa: E402
from deploy.log_reader import read_run  # noqa: E402
from deploy.runner import run_daemon  # noqa: E402


def build_logs(folder: Path, duration_s: float) -> tuple[Path, Path]:
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    paths = []
    for seed in (0, 1):
        path = folder / f"walk_{duration_s:.0f}s_seed{seed}.mcap"
        if not path.exists():
            run_daemon(cfg, lockstep=True, duration_s=duration_s, seed=seed, twist=(0.5, 0.0, 0.2), log_path=path)
        paths.append(path)
    return paths[0], paths[1]


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    fn()  # warm-up: imports, page cache, matplotlib's font cache
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return float(np.percentile(samples, 50)), float(np.percentile(samples, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="seconds of each log (default 600)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--logs", type=Path, help="folder to keep the logs in between runs (default: a temp dir)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.logs or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        a, b = build_logs(folder, args.duration)
        out = Path(tmp) / "report"
        load = timed(lambda: (read_run(a), read_run(b)), args.repeat)
        full = timed(lambda: compare_runs(a, b, out), args.repeat)
        bare = timed(lambda: compare_runs(a, b, out, plots=False), args.repeat)
        mb = (a.stat().st_size + b.stat().st_size) / 2**20
        print(f"read both logs ({args.duration:.0f} s each, {mb:.0f} MB)  p50 {load[0]:6.2f} s  p99 {load[1]:6.2f} s"
              "  (baseline)")
        print(f"compare, with plots + report      p50 {full[0]:6.2f} s  p99 {full[1]:6.2f} s  "
              f"ratio to read {full[0] / load[0]:.2f}")
        print(f"compare, metrics only             p50 {bare[0]:6.2f} s  p99 {bare[1]:6.2f} s  "
              f"ratio to read {bare[0] / load[0]:.2f}")


if __name__ == "__main__":
    main()
