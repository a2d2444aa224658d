"""`locokit eval-estimator`: the ekf estimate against the simulator's truth, the policy walking on it."""

from __future__ import annotations

import argparse
from typing import Any

from bus.errors import ConfigError
from deploy.commands import add_config_argument, count, output_file, positive_float, write_json
from deploy.config import load_run_config
from deploy.estimator_eval import TARGETS, accuracy_run, walk_run


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit eval-estimator",
        description="Lockstep daemon sessions with estimator = ekf and the robot file's IMU noise and bias: "
        "(1) accuracy: the policy walks a seeded sequence of commands (a new one every --segment seconds) on the "
        "estimate; velocity, roll/pitch, yaw drift and position drift against the simulator's ground truth; "
        "(2) walk: 0.4 m/s forward on the estimate for --duration seconds (falls, true mean speed). "
        "See docs/estimator.md.",
    )
    add_config_argument(p)
    p.add_argument("--policy", help="policy contract; overrides [daemon] policy")
    p.add_argument("--duration", type=positive_float, default=60.0, help="seconds of walking per run (default 60)")
    p.add_argument("--segment", type=positive_float, default=5.0,
                   help="seconds per command in the accuracy run (default 5)")
    p.add_argument("--seed", type=count, default=0, help="seed of the commands and the sim's noise (default 0)")
    p.add_argument("--json", type=output_file, help="write the figures to this JSON file")
    return p


def format_results(r: dict[str, Any]) -> str:
    a, w = r["accuracy"], r["walk"]
    lines = [f"locokit eval-estimator: {r['robot']}, {a['duration_s']:.1f} s over {len(a['commands'])} commands, "
             f"{a['distance_m']:.1f} m walked, seed {a['seed']}; fell {a['fell']}"
             + (f" (after the daemon's {a['tripped']!r} trip)" if a["tripped"] else "")]
    for key, target in TARGETS.items():
        verdict = "ok" if a[key] <= target else "OVER"
        lines.append(f"  {key:<24} {a[key]:8.3f}   (target <= {target:g})  {verdict}")
    lines.append(f"  contact agreement {a['contact_agreement']:.3f}, gated blocks {a['gated']}, unhealthy ticks "
                 f"{a['unhealthy_ticks']}, rejected inputs {a['rejected']}")
    v = w["mean_velocity"]
    lines.append(f"- walk {w['command']} for {w['duration_s']:g} s on the estimate: fell {w['fell']}; true mean "
                 f"velocity [{v[0]:+.3f}, {v[1]:+.3f}, {v[2]:+.3f}], forward speed error {w['speed_error']:.3f} m/s")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_run_config(args.config, policy=args.policy, estimator="ekf")
    if cfg.policy_path is None:
        raise ConfigError(f"{args.config}: eval-estimator needs a policy (--policy, or [daemon] policy)")
    if not (args.duration > 0 and args.segment > 0):
        raise ConfigError(f"--duration and --segment: expected > 0 s, got {args.duration} and {args.segment}")
    results = {"config": str(cfg.path), "robot": cfg.robot.name, "policy": str(cfg.policy_path),
               "accuracy": accuracy_run(cfg, args.duration, args.segment, args.seed),
               "walk": walk_run(cfg, duration_s=args.duration, seed=args.seed)}
    print(format_results(results))
    if args.json:
        write_json(args.json, results)
    return 0
