"""`locokit record`: the bus of one robot to MCAP, as a process of its own."""

from __future__ import annotations

import argparse
from pathlib import Path

from deploy.commands import add_config_argument, positive_float
from deploy.config import load_run_config
from deploy.recorder import record_bus


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit record",
        description="Record every message under locokit/<robot_id>/ on the Zenoh bus to MCAP (json + jsonschema, "
        "zstd, Foxglove's FrameTransforms / JointStates channels), from its own process: beside a daemon on the "
        "robot, or on another host. Log times are this process's clock. Stops at --duration or Ctrl-C, and the "
        "file is written out every 0.5 s, so a killed recorder loses at most that (`locokit log recover`). "
        "See docs/logging.md.",
    )
    add_config_argument(p)
    p.add_argument("--out", type=Path, required=True, help="the log to write (.mcap)")
    p.add_argument("--duration", type=positive_float, help="seconds to record (default: until Ctrl-C)")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_run_config(args.config)
    r = record_bus(cfg, args.out, duration_s=args.duration)
    print(f"locokit record: {r['messages']} messages in {r['duration_s']:.1f} s to {r['log']}")
    for key, n in r["topics"].items():
        print(f"  {key:<40} {n}")
    return 0
