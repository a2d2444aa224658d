"""`locokit sim`: the real-time MuJoCo bridge process."""

from __future__ import annotations

import argparse

from deploy.commands import add_config_argument, count, output_file, positive_float, write_json
from deploy.config import load_run_config
from deploy.sim_process import run_sim


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit sim",
        description="Run the MuJoCo bridge on the wall clock as its own process: physics and the joint PD at the "
        "physics rate, publishing locokit/<robot>/sensors and /truth every physics step and applying the newest "
        "locokit/<robot>/joint_command. It holds the robot at its spawn pose until the first command, and damps "
        "on its own when commands stop for the robot's [sim] command_timeout_s. Endpoints: the config's [bus.sim].",
    )
    add_config_argument(p)
    p.add_argument("--duration", type=positive_float, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--seed", type=count, default=0, help="seed of the sensor noise (default 0)")
    p.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer (needs a display)")
    p.add_argument("--report-json", type=output_file, help="write the sim's report (steps, commands, timeouts) here")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_run_config(args.config)
    report = run_sim(cfg, seed=args.seed, duration_s=args.duration, viewer=args.viewer)
    if args.report_json:
        write_json(args.report_json, report.as_dict())
    print(f"locokit sim: {report.steps} physics steps, {report.sim_time_s:.2f} s simulated in "
          f"{report.wall_time_s:.2f} s; {report.commands} commands ({report.rejected_commands} rejected), "
          f"{report.missed_steps} missed steps, {report.command_timeouts} command timeouts")
    return 0
