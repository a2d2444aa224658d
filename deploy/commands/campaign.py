"""`locokit campaign`: seeded attack episodes in lockstep; fall rate, time to fall, the watchdog's verdicts."""

from __future__ import annotations

import argparse
import shlex
from typing import Any

from bus.errors import ConfigError
from deploy.campaign import CampaignSettings, run_campaign, shrink
from deploy.commands import (
    add_config_argument,
    count,
    non_negative_float,
    output_file,
    positive_float,
    positive_int,
    twist,
    write_json,
)
from deploy.config import load_run_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit campaign",
        description="Many seeded attack episodes in lockstep on every core: each a fresh daemon session that walks a "
        "random command from the paper's command space (or --command), then runs the attack source for --duration "
        "seconds inside the daemon, bounded by the robot's [attack] envelope (x --scale), the watchdog off and "
        "evaluated in shadow. Reports fall rate, time to fall (from arming), roll rate at the fall, and whether the "
        "watchdog would have stopped each fall at least 0.1 s before the robot was down. --shrink searches the "
        "smallest envelope scale that still makes the robot fall. See docs/attacks.md.",
    )
    add_config_argument(p)
    p.add_argument("--attack", required=True, metavar="SOURCE", help="st1..st4, constant, sinusoid, replay, learned, "
                   "or a learned adversary's file (adversary.pt or adversary.toml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an option of the source")
    p.add_argument("--command", type=twist, metavar="VX,VY,WZ", help="walk this command in every trial instead of a "
                   "random one within ±0.5 each (the paper's didactic experiment: 0.4,0,0); refused outside the "
                   "policy's command ranges")
    p.add_argument("--settle-jitter", type=non_negative_float, metavar="S",
                   help="each trial walks 0.5 s + U(0, S) before the "
                   "attack is armed, so a deterministic attack meets the gait at another phase in each trial (default "
                   "1 with --command, whose trials would otherwise all be the same episode; 0 with random commands)")
    p.add_argument("--trials", type=positive_int, default=100, help="episodes (default 100)")
    p.add_argument("--duration", type=positive_float, default=10.0, help="seconds of attack per episode (default 10)")
    p.add_argument("--scale", type=non_negative_float, default=1.0,
                   help="the envelope's scale (default 1: the robot's)")
    p.add_argument("--estimator", choices=("truth", "ekf"), default="truth",
                   help="state the policy observes (default truth, as eval-policy: the policy's own robustness)")
    p.add_argument("--attack-state", choices=("estimate", "truth"), default="estimate",
                   help="state the attack source observes: the daemon's estimate, the one the policy walks on "
                   "(default), or the simulator's ground truth, whatever --estimator is (with --estimator ekf, "
                   "whether an adversary's loss on the estimate is its own observation or the policy's)")
    p.add_argument("--policy-truth", type=_fields, default=(), metavar="INPUTS",
                   help="these of the policy's estimated inputs from the simulator's ground truth instead, comma-"
                   "separated: lin_vel, ang_vel, orientation (with --estimator ekf: which of the estimate's inputs "
                   "changes what an attack does; the watchdog and the attack keep the estimate)")
    p.add_argument("--policy", help="policy contract; overrides [daemon] policy")
    p.add_argument("--seed", type=count, default=0, help="seed of the commands, the attacks and the sim (default 0)")
    p.add_argument("--jobs", type=positive_int, default=2, help="worker processes (default 2: both cores here)")
    p.add_argument("--shrink", action="store_true", help="bisect the envelope scale in [0, --scale] for the smallest "
                   "that still makes the robot fall (6 steps, --trials each)")
    p.add_argument("--json", type=output_file, help="write the summary and every trial to this JSON file")
    p.add_argument("--card", type=output_file, help="write the result into this adversary card's evaluation section "
                   "(e.g. configs/adversaries/<name>/CARD.md)")
    return p


def _fields(text: str) -> tuple[str, ...]:
    return tuple(f.strip() for f in text.split(",") if f.strip())


def format_results(r: dict[str, Any]) -> str:
    w = r["watchdog"]
    mean = "–" if r["time_to_fall_mean_s"] is None else f"{r['time_to_fall_mean_s']:.2f}"
    low = "–" if r["time_to_fall_min_s"] is None else f"{r['time_to_fall_min_s']:.2f}"
    roll = "–" if r["roll_rate_at_fall_mean"] is None else f"{r['roll_rate_at_fall_mean']:.2f}"
    return "\n".join([
        f"locokit campaign: {r['robot']}, attack {r['attack']} at envelope x{r['scale']:g}, {r['trials']} trials, "
        + ("random commands" if r["settings"]["command"] is None
           else "command {:g},{:g},{:g}".format(*r["settings"]["command"]))
        + (", the attack observing the ground truth" if r["settings"].get("attack_sees_truth") else "")
        + (f", the policy's {' and '.join(r['settings']['policy_truth'])} from the ground truth"
           if r["settings"].get("policy_truth") else ""),
        "  | falls | fall rate | time to fall mean / min (s) | roll rate at fall (rad/s) | watchdog: caught / late "
        "or missed / false trips |",
        f"  | {r['falls']} | {r['fall_rate']:.3f} | {mean} / {low} | {roll} | {w['caught']} / {w['late_or_missed']} "
        f"/ {w['false_trips']} |",
    ])


def main(argv: list[str]) -> int:
    from attacker.sources import parse_options

    args = parser().parse_args(argv)
    if args.card and args.shrink:   # refused before the trials, not after them
        raise ConfigError("--card: only for a campaign, not --shrink")
    cfg = load_run_config(args.config, policy=args.policy, estimator=args.estimator)
    try:
        cfg.robot.attack.scaled(args.scale)
    except ValueError as exc:   # the widest envelope the campaign (or --shrink's bisection) would run
        raise ConfigError(f"--scale {args.scale:g}: {cfg.robot_file} [attack] x {args.scale:g}: {exc}") from None
    settings = CampaignSettings(trials=args.trials, episode_s=args.duration, scale=args.scale, seed=args.seed,
                                command=args.command, settle_jitter_s=args.settle_jitter,
                                attack_sees_truth=args.attack_state == "truth", policy_truth=args.policy_truth)
    options = parse_options(args.set)
    if args.shrink:
        result = shrink(cfg, args.attack, settings, options=options, jobs=args.jobs)
        lines = [f"locokit campaign --shrink: {args.attack}"]
        lines += [f"  scale {t['scale']:.4f}: {t['falls']} / {t['trials']} falls" for t in result["tried"]]
        lines.append(f"  smallest scale that fells the robot: {result['smallest_falling_scale']}")
        text = "\n".join(lines)
    else:
        result = run_campaign(cfg, args.attack, settings, options=options, jobs=args.jobs)
        text = format_results(result)
    if args.json:
        write_json(args.json, result)
    if args.card:
        from deploy.training.adversary_export import write_campaign_evaluation

        write_campaign_evaluation(args.card, "locokit campaign " + shlex.join(argv), result)
    print(text)
    return 0
