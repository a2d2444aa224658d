"""`locokit run`: the daemon."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bus.errors import ConfigError
from deploy.commands import add_config_argument, count, non_negative_float, output_file, twist, write_json
from deploy.config import load_run_config
from deploy.policy_eval import check_command
from deploy.runner import run_daemon


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit run",
        description="Run the robot-side daemon: a 50 Hz loop of bridge -> estimator -> policy -> bridge. "
        "With --lockstep the MuJoCo bridge runs in this process on simulated time (deterministic, faster "
        "than real time); without it the daemon runs on the wall clock and exchanges frames over Zenoh with "
        "the bridge process (`locokit sim`), unless the config's [bridge] process is \"inline\".",
    )
    add_config_argument(p)
    p.add_argument("--policy", help="policy contract (.toml beside the exported policy); overrides [daemon] policy")
    p.add_argument("--estimator", choices=("ekf", "truth"),
                   help="overrides [daemon] estimator: ekf (IMU + leg odometry) or truth (the simulator's state)")
    p.add_argument("--watchdog", choices=("on", "off"),
                   help="overrides [daemon] watchdog; off only in simulation, for comparison runs that may fall "
                   "(the e-stop, exceptions and non-finite values still damp); docs/safety.md")
    p.add_argument("--attack", metavar="SOURCE",
                   help="run an attack source inside the daemon (st1..st4, constant, sinusoid, replay, learned; "
                   "docs/attacks.md), armed at --attack-start; the robot's [attack] envelope bounds it")
    p.add_argument("--attack-start", type=non_negative_float, metavar="T",
                   help="seconds on the run's clock at which --attack is armed (default 0)")
    p.add_argument("--attack-set", action="append", default=[], metavar="KEY=VALUE",
                   help="an option of the attack source, e.g. --attack-set base_force=0,20,0 (repeatable)")
    p.add_argument("--attack-scale", type=non_negative_float, metavar="S",
                   help="scale the robot's attack envelope (above 1: simulation only, past the field limits)")
    p.add_argument("--lockstep", action="store_true", help="simulated time, in-process bus and bridge")
    p.add_argument("--duration", type=non_negative_float, default=20.0, help="seconds on the run's clock (default 20)")
    p.add_argument("--twist", type=twist, default=(0.0, 0.0, 0.0),
                   help="constant operator command VX,VY,WZ in m/s, m/s, rad/s (default 0,0,0); "
                   "refused outside the policy's command ranges; a twist on the bus replaces it (clamped to them)")
    p.add_argument("--mode", choices=("idle", "stand", "walk"),
                   help="mode to reach at start-up (default: walk with a policy, else stand); walk stands first")
    p.add_argument("--seed", type=count, default=0, help="seed of the sim's noise (default 0)")
    p.add_argument("--log", type=Path, help="record every bus message to this MCAP file")
    p.add_argument("--summary-json", type=output_file, help="write the run summary to this JSON file")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return p


def _fall_time(s: dict) -> str:
    # In real time the sim's clock runs apart from the daemon's, on which the events below are stamped.
    daemon, sim = s["fall_daemon_time_s"], s["fall_time_s"]
    other = f"; {sim:.2f} s on the sim's clock" if abs(daemon - sim) >= 0.005 else ""
    return f" at {daemon:.2f} s ({s['fall_rule']}{other})"


def format_summary(s: dict) -> str:
    h, t = s["base_height_m"], s["timing"]
    vel = s["mean_base_velocity"]
    lines = [
        f"locokit run: {s['robot']} {'lockstep' if s['lockstep'] else 'real time'}, {s['ticks']} ticks, "
        f"{s['sim_time_s']:.2f} s on its clock in {s['wall_time_s']:.2f} s wall ({s['real_time_factor'] or 0:.1f}x)",
        f"  final mode {s['final_mode']}; fell: {s['fell']}" + (_fall_time(s) if s["fell"] else "")
        + ("; INTERRUPTED (Ctrl-C or SIGTERM) before --duration ended" if s["interrupted"] else ""),
    ]
    if h["min"] is not None:
        line = f"  base height min {h['min']:.3f} max {h['max']:.3f} m"
        if h["stand_samples"]:
            line += (f"; standing {h['standing']:.3f} m, max deviation {h['stand_max_deviation']:.4f} m "
                     f"over {h['stand_samples']} settled stand ticks")
        lines.append(line)
    if vel is not None:
        lines.append(f"  mean base velocity ({s['mean_base_velocity_frame']}) "
                     f"[{vel[0]:+.3f}, {vel[1]:+.3f}, {vel[2]:+.3f}] m/s")
    if t["compute_ms"]["p99"] is not None:
        period = t["period_error_ms"]["p99"]
        lines.append(f"  period error p99 {period if period is not None else 0.0:.3f} ms, "
                     f"compute p99 {t['compute_ms']['p99']:.3f} ms, missed deadlines {t['missed_deadlines']}")
    bt = s.get("bridge_timing_ms")
    if bt and bt["tick_to_last_command"]["p50"] is not None:
        labels = {"read_round_trip": "poll to last reply", "write_to_last_frame": "write() to last frame",
                  "tick_to_last_command": "tick to last command", "reply_latency": "reply after its frame"}
        lines.append("  CAN timing: " + ", ".join(f"{labels.get(name, name)} p50 {v['p50']:.2f} / p99 {v['p99']:.2f} ms"
                                                 for name, v in bt.items() if v["p50"] is not None))
    lines.append("  events:")
    lines += [f"    {e['t']:7.2f} s  {e['kind']:<7} {e['rule']:<8} {e['detail']}" for e in s["events"]]
    if s.get("attack"):
        env = s["attack_envelope"]
        lines.append(f"  attack: {s['attack']}; the envelope clamped {env['clamped']} and rate-limited "
                     f"{env['rate_limited']} proposals")
    if dropped := {k: n for k, n in s.get("malformed_messages", {}).items() if n}:
        lines.append("  dropped malformed messages: " + ", ".join(f"{k} {n}" for k, n in dropped.items()))
    if dropped := {k: n for k, n in s.get("overflowed_messages", {}).items() if n}:
        lines.append("  dropped messages beyond an inbox's limit between two ticks (the oldest): "
                     + ", ".join(f"{k} {n}" for k, n in dropped.items()))
    if s["log"]:
        lines.append(f"  log: {s['log']} ({s['log_messages']} bus messages, and their Foxglove twins)"
                     + (f"; INCOMPLETE: {s['log_error']}" if s.get("log_error") else ""))
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.attack_set and not args.attack:   # options of no source: the run would go unattacked in silence
        raise ConfigError(f"--attack-set {args.attack_set[0]}: an option of the attack source; give --attack too")
    if args.attack_start is not None and not args.attack:
        raise ConfigError(f"--attack-start {args.attack_start:g}: when to arm the attack source; give --attack too")
    args.attack_start = args.attack_start or 0.0
    if args.log and args.summary_json and args.log.resolve() == args.summary_json.resolve():
        raise ConfigError(f"--log and --summary-json are one file ({args.log}): the summary would overwrite the log")
    if args.attack and args.duration > 0 and args.attack_start >= args.duration:
        raise ConfigError(f"--attack-start {args.attack_start:g}: expected before the run ends (--duration "
                          f"{args.duration:g} s); the attack would never be armed")
    cfg = load_run_config(args.config, policy=args.policy, estimator=args.estimator, watchdog=args.watchdog,
                          attack_scale=args.attack_scale)
    from attacker.sources import parse_options

    if cfg.policy_path is not None:
        check_command(cfg, args.twist, "--twist")
    summary = run_daemon(cfg, lockstep=args.lockstep, duration_s=args.duration, seed=args.seed, twist=args.twist,
                         mode=args.mode, log_path=args.log, attack=args.attack, attack_start_s=args.attack_start,
                         attack_options=parse_options(args.attack_set) if args.attack_set else None)
    if args.summary_json:
        write_json(args.summary_json, summary)
    if not args.quiet:
        print(format_summary(summary))
    if summary.get("log_error"):   # the run went on; its log did not, and that must not pass for a whole one
        print(f"locokit run: the log {summary['log']} is incomplete: {summary['log_error']}", file=sys.stderr)
        return 1
    return 0
