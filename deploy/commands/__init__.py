"""One module per `locokit` command; each `main(argv) -> int` parses and calls one library function."""

from __future__ import annotations

import argparse
import math
from pathlib import Path


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """The run config every command takes, named the same way everywhere."""
    parser.add_argument("--config", required=True, type=Path,
                        help="run config, e.g. configs/a1_sim.toml (docs/config.md)")


def twist(text: str) -> tuple[float, float, float]:
    """An argparse type: VX,VY,WZ, three finite numbers (m/s, m/s, rad/s)."""
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise argparse.ArgumentTypeError(f"expected VX,VY,WZ (three finite numbers, m/s m/s rad/s), got {text!r}")
    return parts  # type: ignore[return-value]
