"""`locokit attack`: an attack source publishing on the bus."""

from __future__ import annotations

import argparse
from pathlib import Path

from attacker.sources import SOURCES, parse_options
from bus.errors import ConfigError
from deploy.attack_process import run_attack
from deploy.commands import add_config_argument, count, non_negative_float, positive_float
from deploy.config import load_run_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit attack",
        description="Publish AttackFrames from a source on locokit/<robot>/attack every 1/--rate-hz s, until "
        "--duration or Ctrl-C. The daemon applies them only while the operator has armed attacks (console: a), "
        "clamped and rate-limited by the envelope of its own config. Sources: st1..st4 (the paper's standard "
        "tests), constant, sinusoid, replay (--log), learned (--adversary, or the adversary's file as --source). "
        "Endpoints: the config's [bus.console]. "
        "See docs/attacks.md.",
    )
    add_config_argument(p)
    p.add_argument("--source", required=True, metavar="SOURCE",
                   help=f"the attack source: one of {', '.join(sorted(SOURCES))}, or a learned adversary's file "
                   "(adversary.pt or its adversary.toml contract)")
    p.add_argument("--seed", type=count, default=0, help="seed of the source's random draws (default 0)")
    p.add_argument("--rate-hz", type=positive_float, help="frames per second (default: the daemon's tick rate)")
    p.add_argument("--duration", type=positive_float, help="seconds to attack (default: until Ctrl-C)")
    p.add_argument("--scale", type=non_negative_float, default=1.0,
                   help="multiply every proposal (default 1; above 1 the daemon clamps it to its envelope)")
    p.add_argument("--set", dest="options", action="append", default=[], metavar="NAME=VALUE",
                   help="a source option, repeatable, e.g. base_force=0,20,0 or interval_s=3 (docs/attacks.md)")
    p.add_argument("--log", type=Path, help="replay: the MCAP log whose attack frames to replay")
    p.add_argument("--adversary", type=Path, help="learned: the adversary's contract TOML")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    options: dict[str, object] = dict(parse_options(args.options))
    for flag, source, option in (("--log", "replay", "log"), ("--adversary", "learned", "contract")):
        value = getattr(args, flag.lstrip("-"))
        if value is not None:
            if args.source != source:
                raise ConfigError(f"{flag}: only for --source {source}, got --source {args.source}")
            options[option] = value
    cfg = load_run_config(args.config)
    r = run_attack(cfg, args.source, seed=args.seed, rate_hz=args.rate_hz, duration_s=args.duration,
                   scale=args.scale, options=options)
    print(f"locokit attack: {r.frames} frames of {r.source} (seed {args.seed}) in {r.duration_s:.1f} s, "
          f"{r.missed} missed deadlines, stopped by {r.stopped}"
          + (f"; {r.observed} proposals saw the robot's state" if r.source == "learned" else ""))
    return 0
