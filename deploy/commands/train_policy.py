"""`locokit train-policy`: PPO (rsl_rl) on the batched MuJoCo task, then export with the contract."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.commands import count, positive_int
from deploy.training.config import load_train_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit train-policy",
        description="Train a locomotion policy with PPO (rsl-rl-lib) on many MuJoCo robots at once (the daemon's "
        "own model and PD law), then export it to TorchScript and ONNX with its policy contract and a card. "
        "Every value comes from the training config (docs/training.md). One JSON line per iteration goes to "
        "<run_dir>/progress.jsonl and a checkpoint every save_interval iterations to <run_dir>/model_<it>.pt.",
    )
    p.add_argument("--config", required=True, type=Path, help="training config, e.g. configs/train/a1_flat.toml")
    p.add_argument("--resume", type=Path, help="continue from this checkpoint (networks, optimiser, iteration, "
                   "random generators); the environments start fresh episodes")
    p.add_argument("--max-iterations", type=positive_int, help="total iterations, counting those before --resume "
                   "(default: the config's [runner] max_iterations)")
    p.add_argument("--num-envs", type=positive_int, help="environments (default: the config's [task] num_envs)")
    p.add_argument("--seed", type=count, help="seed (default: the config's)")
    p.add_argument("--run-dir", type=Path, help="checkpoints and log (default: the config's run_dir)")
    p.add_argument("--export-dir", type=Path, help="where the exported policy goes (default: the config's)")
    p.add_argument("--no-export", action="store_true", help="train only; export later with locokit export-policy")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (the per-iteration lines stay)")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_train_config(args.config, seed=args.seed, run_dir=args.run_dir, export_dir=args.export_dir,
                            max_iterations=args.max_iterations, num_envs=args.num_envs)
    from deploy.training.trainer import train  # torch and rsl_rl load only once the config is good

    try:
        result = train(cfg, resume=args.resume, progress=not args.no_progress)
    except KeyboardInterrupt:
        return 130  # the trainer has saved a checkpoint and said where
    print(f"locokit train-policy: {result.iterations} iterations, {result.samples:,} samples, "
          f"{result.wall_time_s / 60:.1f} min; checkpoint {result.checkpoint}")
    if not args.no_export:
        from deploy.training.export import export_checkpoint

        written = export_checkpoint(cfg, result.checkpoint)
        print("exported: " + ", ".join(str(p) for p in written.values()))
    return 0
