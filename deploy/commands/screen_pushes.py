"""`locokit screen-pushes`: the daemon's push suite run in the batch environment, thousands of trials at once."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from bus.errors import ConfigError
from deploy.commands import count, output_file, write_json
from deploy.contract import COMMAND_KEYS
from deploy.training.config import load_train_config
from deploy.training.push_screen import PushScreen, load_screen_policy, screen_checkpoints, screen_policy


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit screen-pushes",
        description="Falls of a policy in the paper's push trials (half constant random pushes, half random pushes "
        "at 0.5 Hz, up to the robot's push bound, random commands in ±0.5), run all at once in the training physics "
        "on the robot's nominal model, its tracking RMSE over eval-policy's 45-command grid, batched the same "
        "way, and its mean speed in eval-policy's 60 s walk at 0.4 m/s: a fast ranking of policies or checkpoints. "
        "The daemon's trials (`locokit eval-policy`) remain the "
        "measure; see docs/training.md for how the two agree.",
    )
    p.add_argument("--config", required=True, type=Path,
                   help="the training config the policy was trained with (robot, gains, action scale), e.g. "
                   "configs/train/anymal_c_flat_700.toml")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--policy", type=Path, help="an exported policy's TorchScript contract (policy.toml)")
    which.add_argument("--checkpoint", type=Path, nargs="+", help="rsl_rl checkpoints (model_<N>.pt) of the config")
    d = PushScreen()
    p.add_argument("--trials", type=int, default=d.trials, help="in all, half of each kind (default: %(default)s)")
    p.add_argument("--seed", type=count, default=d.seed, help="the trials' seed (default: %(default)s)")
    p.add_argument("--json", type=output_file, help="write the falls, the tracking RMSE and the walk here as JSON")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_train_config(args.config)
    try:
        screen = PushScreen(trials=args.trials, seed=args.seed)
    except ValueError as exc:
        raise ConfigError(f"--trials/--seed: {exc}") from None
    if args.checkpoint:   # a checkpoint's deployed commands are its training task's
        ranges = {k: getattr(cfg.task, k) for k in COMMAND_KEYS}
        rows = screen_checkpoints(cfg, args.checkpoint, screen, ranges)
    else:
        policy, ranges = load_screen_policy(cfg, args.policy)
        rows = [{"policy": str(args.policy), **screen_policy(cfg, policy, screen, ranges, str(args.policy))}]
    if args.json:
        write_json(args.json, {"config": str(args.config), "screen": dataclasses.asdict(screen), "rows": rows},
                   default=str)
    return 0
