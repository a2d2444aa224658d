"""`locokit robustify`: finetune a policy with some environments under a frozen adversary, then export it."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus.errors import ConfigError
from deploy.commands import count, non_negative_float, positive_int
from deploy.training.robustify import load_robustify_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit robustify",
        description="Finetune a locomotion policy against a learned adversary (the paper's patch step): the policy's "
        "own task, rewards and PPO from its training config, the actor warm-started from the exported policy (and the "
        "critic from its training checkpoint if given, else fitted first with the actor frozen), a fraction of the "
        "environments (default 5 %) attacked by the frozen adversary through the envelope and the rest under the "
        "usual randomisation; then export it with its contract and a card: the last checkpoint, or with a [select] "
        "table the one that falls least in the batched push screen. See docs/adversaries.md.",
    )
    p.add_argument("--config", required=True, type=Path, help="e.g. configs/robustify/anymal_c_base_force.toml")
    p.add_argument("--adversary", type=Path, help="the adversary's contract (default: the config's)")
    p.add_argument("--policy", type=Path, help="the exported policy's contract to start from (default: the config's)")
    p.add_argument("--checkpoint", type=Path, help="the policy's rsl_rl checkpoint: warm-starts the critic too")
    p.add_argument("--fraction", type=non_negative_float,
                   help="share of environments under attack, 0 to 1 (default: the config's)")
    p.add_argument("--anchor-coef", type=non_negative_float,
                   help="hold the actor near its start on the unattacked environments, 0 = off (default: the config's)")
    p.add_argument("--max-iterations", type=positive_int, help="finetuning iterations after the critic's warm-up")
    p.add_argument("--num-envs", type=positive_int,
                   help="environments (default: the training config's [task] num_envs)")
    p.add_argument("--seed", type=count, help="seed (default: the config's)")
    p.add_argument("--run-dir", type=Path, help="checkpoints and log (default: the config's run_dir)")
    p.add_argument("--export-dir", type=Path, help="where the finetuned policy goes (default: the config's)")
    p.add_argument("--no-export", action="store_true", help="train only")
    p.add_argument("--no-select", action="store_true", help="export the last checkpoint even with a [select] table")
    p.add_argument("--select-only", action="store_true",
                   help="no training: screen the run directory's checkpoints as [select] says and export the one "
                   "that falls least (a finished run, or one stopped early)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (the per-iteration lines stay)")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.select_only and (args.no_select or args.no_export):
        raise ConfigError("--select-only exports the chosen checkpoint; it cannot go with --no-select or --no-export")
    cfg = load_robustify_config(args.config, adversary=args.adversary, policy=args.policy, checkpoint=args.checkpoint,
                                adversary_fraction=args.fraction, anchor_coef=args.anchor_coef,
                                max_iterations=args.max_iterations, seed=args.seed,
                                num_envs=args.num_envs, run_dir=args.run_dir, export_dir=args.export_dir)
    from deploy.training.robustify import CheckpointScreen, export_robust, robustify, select_checkpoint

    if args.select_only:
        chosen, rows = select_checkpoint(cfg)
    else:
        selecting = cfg.file.select is not None and not args.no_select and not args.no_export
        screen = CheckpointScreen(cfg) if selecting else None
        try:
            result = robustify(cfg, progress=not args.no_progress, screen=screen)
        except KeyboardInterrupt:
            return 130
        print(f"locokit robustify: {result.iterations} iterations ({cfg.warmup} critic warm-up), {result.samples:,} "
              f"samples, {result.wall_time_s / 60:.1f} min; checkpoint {result.checkpoint}")
        if args.no_export:
            return 0
        chosen, rows = (screen.choose(result.checkpoint), screen.rows) if screen else (result.checkpoint, None)
    written = export_robust(cfg, chosen, rows)
    print("exported: " + ", ".join(str(p) for p in written.values()))
    return 0
