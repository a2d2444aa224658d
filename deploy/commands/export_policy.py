"""`locokit export-policy`: a training checkpoint to TorchScript + ONNX with contracts and a card."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.training.config import load_train_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit export-policy",
        description="Export a `locokit train-policy` checkpoint: policy.pt + policy.toml (TorchScript), policy.onnx "
        "+ policy_onnx.toml (ONNX), each contract's golden pair computed with the exported file and loaded back "
        "through the daemon's policy runner, and CARD.md (command, seed, samples, wall time, reward terms).",
    )
    p.add_argument("--config", required=True, type=Path, help="the training config the checkpoint was trained with")
    p.add_argument("--checkpoint", required=True, type=Path, help="a model_<it>.pt from the run directory")
    p.add_argument("--export-dir", type=Path, help="where to write (default: the config's export_dir)")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_train_config(args.config, export_dir=args.export_dir)
    from deploy.training.export import export_checkpoint

    written = export_checkpoint(cfg, args.checkpoint)
    print("exported: " + ", ".join(str(p) for p in written.values()))
    return 0
