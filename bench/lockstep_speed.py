"""Lockstep speed of the full stack on one core, as ticks/s and a multiple of real time.

Full stack: MuJoCo bridge (4 physics steps with the PD per tick, IMU model, ground truth),
the config's estimator (ekf for the A1), observation, a legged_gym-size policy ([512, 256, 128], TorchScript and
ONNX), the mode machine, and every publication on the in-process bus. Baseline measured in the
same run: physics alone (the bridge stepped with no daemon). Target: >= 1500 ticks/s (30x).

    .venv/bin/python bench/lockstep_speed.py [--ticks 3000]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.config import load_run_config  # noqa: E402
from deploy.daemon import Daemon  # noqa: E402
from deploy.stack import build_stack, make_mujoco_bridge  # noqa: E402
from deploy.zero_policy import export_zero_policy  # noqa: E402


def physics_only(cfg, ticks: int) -> float:
    bridge = make_mujoco_bridge(cfg, 0)
    bridge.open()
    period = cfg.daemon.control_period_s
    t0 = time.perf_counter()
    for k in range(1, ticks + 1):
        bridge.advance_to(k * period)
    return ticks / (time.perf_counter() - t0)


def full_stack(cfg, ticks: int, policy: Path | None) -> float:
    run_cfg = load_run_config(cfg.path, policy=str(policy)) if policy else cfg
    stack = build_stack(run_cfg, lockstep=True, seed=0)
    try:
        daemon = Daemon(run_cfg, stack, target_mode="walk" if policy else "stand")
        # warm-up, past the stand ramp, so the measured ticks are all in the target mode
        daemon.run(run_cfg.robot.stand.ramp_s + 1.0)
        assert daemon.mode == ("walk" if policy else "stand"), daemon.mode
        t0 = time.perf_counter()
        daemon.run(ticks * run_cfg.daemon.control_period_s)
        return ticks / (time.perf_counter() - t0)
    finally:
        stack.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=3000)
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "a1_sim.toml")
    args = parser.parse_args()
    cfg = load_run_config(args.config)
    rate_hz = 1.0 / cfg.daemon.control_period_s
    with tempfile.TemporaryDirectory() as tmp:
        contracts = export_zero_policy(cfg.robot, Path(tmp))
        base = physics_only(cfg, args.ticks)
        print(f"physics only           {base:8.0f} ticks/s  {base / rate_hz:6.1f}x real time  (baseline)")
        for label, policy in (("stand, no policy", None), ("walk, TorchScript", contracts["torchscript"]),
                              ("walk, ONNX", contracts["onnx"])):
            rate = full_stack(cfg, args.ticks, policy)
            print(f"full stack {label:<18s} {rate:8.0f} ticks/s  {rate / rate_hz:6.1f}x real time  "
                  f"ratio to physics only {rate / base:.2f}")


if __name__ == "__main__":
    main()
