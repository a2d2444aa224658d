"""`locokit eval-policy`: walk, tracking and push trials of a policy in the lockstep daemon."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bus.errors import ConfigError
from deploy.commands import add_config_argument, count, output_file, positive_int, write_json
from deploy.config import load_run_config
from deploy.policy_eval import PUSH_KINDS, EvalSettings, evaluate

SUITES = ("walk", "tracking", "push")


def _suites(text: str) -> tuple[str, ...]:
    names = tuple(s for s in text.split(",") if s)
    if not names or any(s not in SUITES for s in names):
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {','.join(SUITES)}, got {text!r}")
    return names


def _push_trial(text: str) -> tuple[str, int]:
    kind, _, index = text.partition(":")  # the kind and the range are EvalSettings' to check
    if not index.isdigit():
        raise argparse.ArgumentTypeError(f"expected KIND:N with KIND one of {', '.join(PUSH_KINDS)}, got {text!r}")
    return kind, int(index)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit eval-policy",
        description="Trials of a policy in the daemon (lockstep; ground-truth state unless --estimator ekf), each "
        "a fresh session: walk (0.4 m/s forward for 60 s: falls, mean speed), tracking (a grid of commands over the "
        "policy's ranges, lateral within +-0.5 m/s: velocity RMSE once settled), push (the paper's ST1 constant random "
        "push and ST2 random pushes at 0.5 Hz, up to the robot's max_push_force_n: falls). See docs/training.md.",
    )
    add_config_argument(p)
    p.add_argument("--policy", help="policy contract; overrides [daemon] policy")
    p.add_argument("--watchdog", choices=("on", "off"), default="off",
                   help="the watchdog in the trials (default off: the trials measure the policy, falls included)")
    p.add_argument("--estimator", choices=("truth", "ekf"), default="truth",
                   help="state the policy observes (default truth: the policy's own figures, whatever the config says)")
    p.add_argument("--suite", type=_suites,
                   help="comma-separated: walk,tracking,push (default all; push alone with --push-trial)")
    p.add_argument("--push-trials", type=positive_int, default=200, help="trials per push kind (default 200)")
    p.add_argument("--push-trial", type=_push_trial, action="append", default=[], metavar="KIND:N",
                   help="run only this push trial of the seed's suite (repeatable), exactly as the full suite runs it: "
                   "e.g. constant:19 to look again at a fall an earlier --json listed")
    p.add_argument("--seed", type=count, default=0, help="seed of the trials' commands, pushes and sim noise")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="worker processes for tracking and push trials (default 1)")
    p.add_argument("--json", type=output_file, help="write every result to this JSON file")
    p.add_argument("--card", type=Path, help="write the summary into this policy card's evaluation section")
    return p


def format_results(r: dict[str, Any]) -> str:
    lines = [f"locokit eval-policy: {r['robot']}, policy {r['policy']}"]
    if w := r.get("walk"):
        v = w["mean_velocity"]
        lines.append(f"- walk {w['command']} for {w['duration_s']:g} s: fell {w['fell']}; mean velocity "
                     f"[{v[0]:+.3f}, {v[1]:+.3f}, {v[2]:+.3f}], forward speed error {w['speed_error']:.3f} m/s")
    if t := r.get("tracking"):
        lines.append(f"- tracking over {t['commands']} commands: RMSE linear {t['rmse_lin']:.3f} m/s, yaw "
                     f"{t['rmse_yaw']:.3f} rad/s; falls {t['falls']}; worst linear {t['worst_lin']['rmse_lin']:.3f} "
                     f"at {t['worst_lin']['command']}, worst yaw {t['worst_yaw']['rmse_yaw']:.3f} at "
                     f"{t['worst_yaw']['command']}")
    for kind, pr in (r.get("push") or {}).items():
        fallen = f" ({', '.join(str(f['trial']) for f in pr['fallen'])})" if "only" in pr and pr["falls"] else ""
        lines.append(f"- push {kind}: {pr['falls']} falls{fallen} in {pr['trials']} trials of {pr['trial_s']:g} s, "
                     f"up to {pr['max_force_n']:g} N")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_run_config(args.config, policy=args.policy, estimator=args.estimator, watchdog=args.watchdog)
    if cfg.policy_path is None:
        raise ConfigError(f"{args.config}: eval-policy needs a policy (--policy, or [daemon] policy in the config)")
    if args.card is not None and args.push_trial:
        raise ConfigError("--card with --push-trial: a card's evaluation is the whole suite, not chosen trials")
    if args.card is not None and args.suite and set(args.suite) != set(SUITES):
        raise ConfigError(f"--card with --suite {','.join(args.suite)}: a card's evaluation is the whole suite "
                          f"({','.join(SUITES)}), which would replace the one it has")
    if args.card is not None and not args.card.is_file():
        raise ConfigError(f"--card {args.card}: no such card (export-policy writes one)")
    settings = EvalSettings(push_trials=args.push_trials, seed=args.seed, push_only=tuple(args.push_trial))
    suites = args.suite or (("push",) if args.push_trial else SUITES)
    results = evaluate(cfg, suites, settings, jobs=args.jobs)
    text = format_results(results)
    print(text)
    if args.json:
        write_json(args.json, results)
    if args.card:
        from deploy.training.export import write_evaluation

        cmd = " ".join(["locokit eval-policy", *argv])
        write_evaluation(args.card, f"## Evaluation\n\n`{cmd}`\n\n{text.split(chr(10), 1)[1]}\n")
    return 0
