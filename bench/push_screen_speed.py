"""Cost per push trial: the batched push screen (`locokit screen-pushes`) against the daemon's own trials
(`locokit eval-policy --suite push`), both on one core, the same policy, in one run.

The screen runs `--screen-trials` trials at once in the batch environment (one physics thread); the daemon runs
`--daemon-trials` of eval-policy's push suite one after another in this process (eval-policy --jobs N spreads them
over N processes, which the ratio does not change). Each is 10 s of pushing after its settle, half constant and half
at 0.5 Hz. Printed: seconds per trial of each and the daemon / screen ratio; docs/training.md says how their falls
agree.

    .venv/bin/python bench/push_screen_speed.py [--config configs/anymal_c_sim.toml]
        [--train-config configs/train/anymal_c_flat_700.toml]
        [--policy configs/policies/anymal_c_flat_700_push/policy.toml] [--screen-trials 512] [--daemon-trials 8]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.config import load_run_config  # noqa: E402
from deploy.policy_eval import EvalSettings, evaluate_pushes  # noqa: E402
from deploy.training.config import load_train_config  # noqa: E402
from deploy.training.push_screen import PushScreen, load_screen_policy, screen_pushes  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/anymal_c_sim.toml", help="the run config of the daemon's trials")
    p.add_argument("--train-config", default="configs/train/anymal_c_flat_700.toml", help="the screen's task")
    p.add_argument("--policy", default="configs/policies/anymal_c_flat_700_push/policy.toml")
    p.add_argument("--screen-trials", type=int, default=512)
    p.add_argument("--daemon-trials", type=int, default=8, help="in all, half of each kind")
    args = p.parse_args()
    torch.set_num_threads(1)

    train = dataclasses.replace(load_train_config(ROOT / args.train_config), num_threads=1)
    policy, _ = load_screen_policy(train, ROOT / args.policy)
    t0 = time.perf_counter()
    falls = screen_pushes(train, policy, PushScreen(trials=args.screen_trials))
    screen_s = (time.perf_counter() - t0) / args.screen_trials

    cfg = load_run_config(ROOT / args.config, policy=str(ROOT / args.policy), estimator="truth", watchdog="off")
    settings = EvalSettings(push_trials=args.daemon_trials // 2)
    t0 = time.perf_counter()
    daemon = {kind: evaluate_pushes(cfg, settings, kind)["falls"] for kind in ("constant", "periodic")}
    daemon_s = (time.perf_counter() - t0) / args.daemon_trials

    print(f"screen: {args.screen_trials} trials, {screen_s * 1000:.1f} ms per trial (falls {falls['constant']} + "
          f"{falls['periodic']})")
    print(f"daemon: {args.daemon_trials} trials, {daemon_s * 1000:.1f} ms per trial (falls {daemon['constant']} + "
          f"{daemon['periodic']})")
    print(f"daemon / screen per trial: {daemon_s / screen_s:.1f}x")


if __name__ == "__main__":
    main()
