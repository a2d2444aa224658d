"""`locokit eval-adversary`: a trained adversary on the training physics — fall rate, time to fall, smoothness."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bus.errors import ConfigError
from deploy.commands import count, output_file, positive_int, write_json
from deploy.training.adversary_config import load_adversary_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit eval-adversary",
        description="Run an exported adversary (or none) against its config's policy in the batch environment it "
        "trained in: one episode per environment, deterministic. Prints the share that fell, the mean time to "
        "fall, and how smooth the applied attack is (mean |change| per tick as a fraction of the range; share of "
        "spectral energy above 5 Hz). Quick; `locokit campaign` is the measure in the daemon itself.",
    )
    p.add_argument("--config", required=True, type=Path, help="the adversary's training config")
    p.add_argument("--adversary", type=Path, help="the exported adversary's contract (default: none, no attack)")
    p.add_argument("--policy", type=Path, help="attack this policy contract instead of the config's")
    p.add_argument("--envs", type=positive_int, default=256, help="episodes, one per environment (default 256)")
    p.add_argument("--seed", type=count, default=12345, help="seed of the environments (default 12345)")
    p.add_argument("--json", type=output_file, help="write the figures to this JSON file")
    return p


def _check_fits(contract: Any, cfg: Any, path: Path) -> None:
    """The batch environment runs the config's outputs, rate, joints and observation terms, not the contract's: a
    contract that differs would be fed another observation, at another rate, than it was trained on."""
    import numpy as np

    def terms(ts: Any) -> list[tuple]:
        return [(t.name, t.size, np.asarray(t.scale).tolist(), np.asarray(t.offset).tolist()) for t in ts]

    differ = [name for name, a, b in (
        ("outputs", list(contract.outputs), list(cfg.adversary.outputs)),
        ("rate_hz", contract.rate_hz, cfg.adversary.rate_hz),
        ("observation terms", terms(contract.terms), terms(cfg.terms)),
        ("observation clip", contract.obs_clip, cfg.obs_clip),
        ("joint_names", list(contract.joint_names), list(cfg.policy_contract.joint_names) if contract.joint_names
         else [])) if a != b]
    if differ:
        raise ConfigError(f"--adversary {path}: {', '.join(differ)} differ from {cfg.path.name}'s, whose batch "
                          f"environment it would run in (evaluate an adversary with the config it was trained with)")


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_adversary_config(args.config, policy=args.policy)
    import torch

    from attacker.adversary import AdversaryNetwork
    from attacker.adversary_contract import load_adversary_contract
    from deploy.training.adversary_trainer import evaluate_in_batch

    torch.set_num_threads(cfg.num_threads)
    actor = None
    if args.adversary is not None:
        contract = load_adversary_contract(args.adversary)
        _check_fits(contract, cfg, args.adversary)
        actor = AdversaryNetwork(contract).module
    result = evaluate_in_batch(cfg, actor, num_envs=args.envs, seed=args.seed)
    result = {"adversary": str(args.adversary) if args.adversary else None, "policy": str(cfg.policy_contract.path),
              **result}
    if args.json:
        write_json(args.json, result)
    t = result["time_to_fall_mean_s"]
    print(f"locokit eval-adversary: {result['falls']}/{result['episodes']} fell ({result['fall_rate']:.1%}), "
          f"time to fall {'-' if t is None else f'{t:.2f} s'}, mean |Δ| per tick {result['mean_abs_delta']:.4f} of "
          f"the range, {result['high_freq_share']:.1%} of the energy above 5 Hz")
    return 0
