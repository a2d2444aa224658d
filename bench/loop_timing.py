"""Real-time loop timing: the daemon on the wall clock at 50 Hz, `locokit sim` in another
process, over Zenoh on loopback.

Figures: period error |period - 20 ms| and tick compute time (p50 / p99 / max), missed
deadlines. Baseline in the same run: the bare wall clock (absolute deadlines, no work), whose
period error is what the machine itself allows. Targets (issue 2): over 5 minutes, period
error p99 <= 1 ms, compute p99 <= 2 ms, no missed deadline on an otherwise idle machine.

    .venv/bin/python bench/loop_timing.py [--duration 300] [--policy CONTRACT | --zero-policy | --stand]

Walks the run config's policy (the trained A1 policy by default); --zero-policy walks a legged_gym-size
[512, 256, 128] actor whose output is zero instead, --stand only stands.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.clock import WallClock  # noqa: E402
from deploy.config import load_run_config  # noqa: E402
from deploy.runner import run_daemon  # noqa: E402
from deploy.zero_policy import export_zero_policy  # noqa: E402


def bare_clock(duration_s: float, period_s: float) -> dict[str, float]:
    clock = WallClock()
    starts = []
    t0 = clock.now()
    for k in range(round(duration_s / period_s)):
        clock.sleep_until(t0 + k * period_s)
        starts.append(clock.now())
    err = np.abs(np.diff(starts) - period_s) * 1e3
    return {"p50": float(np.percentile(err, 50)), "p99": float(np.percentile(err, 99)), "max": float(err.max())}


def steal_ms() -> float:
    """CPU time the hypervisor gave to other guests (all CPUs), from /proc/stat; 0 where unknown."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _line(name: str, fig: dict[str, float], unit: str = "ms") -> str:
    return f"{name:<28s} p50 {fig['p50']:7.3f}  p99 {fig['p99']:7.3f}  max {fig['max']:7.3f} {unit}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=300.0, help="seconds of real-time running (default 300)")
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "a1_sim.toml")
    parser.add_argument("--policy", help="policy contract (default: the config's [daemon] policy)")
    parser.add_argument("--zero-policy", action="store_true", help="walk a [512, 256, 128] actor whose output is 0")
    parser.add_argument("--stand", action="store_true", help="no policy: the embedded default, which stands")
    parser.add_argument("--priority", type=int, help="override [daemon] realtime_priority (SCHED_FIFO 1..99, 0 off)")
    parser.add_argument("--pin", action="store_true", help="pin the daemon to CPU 1 and the sim to CPU 0")
    parser.add_argument("--baseline", type=float, default=10.0, help="seconds of bare-clock baseline (default 10)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        policy = args.policy
        if args.zero_policy and not args.stand:
            policy = str(export_zero_policy(load_run_config(args.config).robot, Path(tmp),
                                            formats=("torchscript",))["torchscript"])
        cfg = load_run_config(args.config, policy=policy)
        if cfg.policy_path is None and not args.stand:
            raise SystemExit(f"{args.config} has no [daemon] policy: give --policy, --zero-policy or --stand")
        policy = str(cfg.policy_path) if cfg.policy_path and not args.stand else None
        if args.priority is not None:
            cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, realtime_priority=args.priority))
        base = bare_clock(args.baseline, cfg.daemon.control_period_s)
        pin = ["taskset", "-c", "0"] if args.pin else []
        if args.pin:
            os.sched_setaffinity(0, {1})
        sim = subprocess.Popen([*pin, sys.executable, "-m", "deploy", "sim", "--config", str(args.config),
                                "--duration", str(args.duration + 30)], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            time.sleep(0.5)
            steal0 = steal_ms()
            s = run_daemon(cfg, lockstep=False, duration_s=args.duration, mode="stand" if args.stand else "walk")
            stolen = steal_ms() - steal0
        finally:
            sim.terminate()
            sim.wait(timeout=10)
    t = s["timing"]
    print(f"loop timing: {s['ticks']} ticks in {s['wall_time_s']:.1f} s, "
          f"policy {Path(policy).name if policy else 'none (stand)'}, realtime_priority "
          f"{cfg.daemon.realtime_priority} (applied: {s['realtime_scheduling']}), final mode {s['final_mode']}, "
          f"fell {s['fell']}")
    print(f"{'steal time (hypervisor)':<28s} {stolen:.0f} ms over the run, both CPUs")
    print(_line("bare clock period error", base) + "  (baseline)")
    print(_line("daemon period error", t["period_error_ms"]))
    print(_line("daemon tick compute", t["compute_ms"]))
    print(f"{'missed deadlines':<28s} {t['missed_deadlines']}")
    ratio = t["period_error_ms"]["p99"] / base["p99"] if base["p99"] > 0 else float("nan")
    print(f"ratio daemon / bare clock, period error p99: {ratio:.2f}")


if __name__ == "__main__":
    main()
