"""`locokit train-adversary`: PPO with the Lipschitz penalty against a fixed policy, then export with the contract."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.commands import count, non_negative_float, positive_int
from deploy.training.adversary_config import load_adversary_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit train-adversary",
        description="Train a learned adversary (PPO from rsl-rl-lib with the Lipschitz penalty λ·Π‖W_i‖∞) against "
        "an exported locomotion policy held fixed, on many MuJoCo robots at once, bounded by the robot file's attack "
        "envelope; then export it to TorchScript with its adversary contract and a card, so `locokit attack` and "
        "`locokit campaign --attack PATH` run it. Every value comes from the config (docs/adversaries.md). One JSON "
        "line per iteration goes to <run_dir>/progress.jsonl.",
    )
    p.add_argument("--config", required=True, type=Path, help="e.g. configs/attack/anymal_c_base_force.toml")
    p.add_argument("--policy", type=Path, help="the policy contract to attack (default: the config's policy)")
    p.add_argument("--resume", type=Path, help="continue from this checkpoint")
    p.add_argument("--max-iterations", type=positive_int, help="total iterations (default: the config's)")
    p.add_argument("--num-envs", type=positive_int, help="environments (default: the config's [task] num_envs)")
    p.add_argument("--lipschitz", type=non_negative_float,
                   help="λ, the Lipschitz penalty's weight (default: the config's)")
    p.add_argument("--seed", type=count, help="seed (default: the config's)")
    p.add_argument("--run-dir", type=Path, help="checkpoints and log (default: the config's run_dir)")
    p.add_argument("--export-dir", type=Path, help="where the adversary goes (default: the config's export_dir)")
    p.add_argument("--no-export", action="store_true", help="train only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (the per-iteration lines stay)")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_adversary_config(args.config, seed=args.seed, run_dir=args.run_dir, export_dir=args.export_dir,
                                policy=args.policy, max_iterations=args.max_iterations, num_envs=args.num_envs,
                                lipschitz_coef=args.lipschitz)
    from deploy.training.adversary_trainer import train_adversary

    try:
        result = train_adversary(cfg, resume=args.resume, progress=not args.no_progress)
    except KeyboardInterrupt:
        return 130
    print(f"locokit train-adversary: {result.iterations} iterations, {result.samples:,} samples, "
          f"{result.wall_time_s / 60:.1f} min; checkpoint {result.checkpoint}")
    if not args.no_export:
        from deploy.training.adversary_export import export_trained_adversary
        from deploy.training.export import relative_to_cwd

        # the options that change what is trained belong to the card's command; where files go does not
        given = {"--policy": args.policy, "--max-iterations": args.max_iterations, "--num-envs": args.num_envs,
                 "--lipschitz": args.lipschitz, "--seed": args.seed,   # a resumed run has another history
                 "--resume": relative_to_cwd(args.resume) if args.resume else None}
        overrides = " ".join(f"{k} {v}" for k, v in given.items() if v is not None)
        print(f"exported: {export_trained_adversary(cfg, result.checkpoint, overrides=overrides)}")
    return 0
