"""`locokit replay`: a logged run again in lockstep simulation, written to a new log."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.commands import count
from deploy.commands.run import format_summary
from deploy.replay import MAX_GAP_S, replay


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit replay",
        description="Re-run a logged run (`locokit run --log`, in sim or on hardware) in lockstep simulation: the "
        "same run config, seed, estimator, watchdog setting and policy (refused if its SHA-256 differs), starting "
        "from the joint angles of the first logged sensor frame, with every logged operator input and attack "
        "(twist, mode, operator, heartbeat, perturbation, attack) put back on the bus before the tick it reached. "
        "Writes a new log: `locokit compare LOG OUT` compares the twin with the original. See docs/logging.md.",
    )
    p.add_argument("log", type=Path, help="the logged run (.mcap); a cut file: `locokit log recover` it first")
    p.add_argument("--out", type=Path, required=True, help="the replay's log (.mcap)")
    p.add_argument("--config", type=Path, help="run config to use (default: the path logged in the metadata)")
    p.add_argument("--seed", type=count, help="seed of the sim's noise (default: the logged seed)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    summary = replay(args.log, args.out, config=args.config, seed=args.seed)
    if not args.quiet:
        print(f"locokit replay: {summary['inputs']} logged inputs put back, start pose {summary['start_pose']}")
        if summary["skipped_sensor_frames"]:
            print(f"  skipped {summary['skipped_sensor_frames']} malformed sensors messages before the first "
                  "well-formed one (its joint angles are the start pose)")
        for what in summary["log_damage"]:   # the run replayed is shorter or has gaps: say so before its figures
            print(f"  the log is damaged: {what}; replayed what was read ({summary['sim_time_s']:.2f} s)")
        if summary["ignored_end_times"]:
            print(f"  ignored {summary['ignored_end_times']} status/tick messages whose log times lie over "
                  f"{MAX_GAP_S:g} s from the rest of the run: they do not set its length")
        print(format_summary(summary))
    return 0
