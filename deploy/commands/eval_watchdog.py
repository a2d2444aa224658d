"""`locokit eval-watchdog`: false trips and caught falls of the robot file's watchdog thresholds."""

from __future__ import annotations

import argparse
from typing import Any

from bus.errors import ConfigError
from deploy.commands import LARGEST, add_config_argument, count, output_file, positive_float, positive_int, write_json
from deploy.config import load_run_config
from deploy.watchdog_eval import WatchdogEvalSettings, evaluate_watchdog


def _scales(text: str) -> tuple[float, ...]:
    try:
        return tuple(positive_float(v) for v in text.split(","))
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected finite numbers > 0 and <= {LARGEST:g} like 1,2.5, "
                                         f"got {text!r}") from None


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit eval-watchdog",
        description="Lockstep trials with the watchdog off (the robot may fall) and the robot file's [watchdog] "
        "rules evaluated in shadow on the same ticks: walks at mixed commands, and the paper's ST1/ST2 push trials "
        "at multiples of max_push_force_n. Reports false trips (trials that did not fall), falls caught at least "
        "0.1 s before the robot was down, lead times, and the falls missed. See docs/safety.md.",
    )
    add_config_argument(p)
    p.add_argument("--policy", help="policy contract; overrides [daemon] policy")
    p.add_argument("--estimator", choices=("ekf", "truth"), help="overrides [daemon] estimator")
    p.add_argument("--walks", type=count, default=5, help="60 s walks at mixed commands (default 5)")
    p.add_argument("--push-trials", type=count, default=40, help="push trials per kind and scale (default 40)")
    p.add_argument("--scales", type=_scales, default=(1.0, 2.5),
                   help="push magnitudes as multiples of max_push_force_n (default 1,2.5)")
    p.add_argument("--seed", type=count, default=0,
                   help="seed of commands, pushes and sim noise (default 0); walk i runs at seed + i, so nearby "
                   "seeds share walks: step it by at least --walks for new ones")
    p.add_argument("--jobs", type=positive_int, default=1, help="worker processes (default 1)")
    p.add_argument("--json", type=output_file, help="write every trial and the summaries to this JSON file")
    return p


def format_results(r: dict[str, Any]) -> str:
    lines = [f"locokit eval-watchdog: {r['robot']} ({r['config']})"]
    for name, g in [("all", r["overall"]), *r["groups"].items()]:
        lead = "" if g["lead_s_min"] is None else (
            f", lead min {g['lead_s_min']:.2f} / median {g['lead_s_median']:.2f} s")
        lines.append(f"  {name:<22} {g['trials']:4d} trials, {g['falls']:3d} falls, caught {g['caught']:3d}"
                     f"{lead}; false trips {g['false_trips']}")
    o = r["overall"]
    if o["caught_by_rule"]:
        lines.append("  caught by: " + ", ".join(f"{k} {v}" for k, v in sorted(o["caught_by_rule"].items())))
    lines += [f"  false trip: {f['group']} seed {f['seed']} at {f['t']:.2f} s: {f['rule']} ({f['detail']})"
              for f in o["false_trip_details"]]
    lines += [f"  late/missed: {m['group']} seed {m['seed']} lead {m['lead_s']}" for m in o["late_or_missed"]]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.walks == 0 and args.push_trials == 0:
        raise ConfigError("--walks 0 and --push-trials 0: no trials to run (expected at least one of them >= 1)")
    cfg = load_run_config(args.config, policy=args.policy, estimator=args.estimator)
    settings = WatchdogEvalSettings(walks=args.walks, push_trials=args.push_trials, push_scales=args.scales,
                                    seed=args.seed)
    result = evaluate_watchdog(cfg, settings, jobs=args.jobs)
    if args.json:
        write_json(args.json, result)
    print(format_results(result))
    return 0
