"""`locokit imu-driver`: a serial MIP IMU published as ImuSample on locokit/<robot_id>/imu."""

from __future__ import annotations

import argparse
import sys

from deploy.commands import add_config_argument, positive_float, positive_int
from deploy.imu_driver import driver_settings, run_imu_driver


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit imu-driver",
        description="Read a MicroStrain MIP IMU (3DM-GX5 / CV7 class) on a serial port and publish each reading, "
        "converted to the base frame by the config's mounting, as ImuSample on locokit/<robot_id>/imu over Zenoh. "
        "The IMU table is the run config's [can.imu] (or a driver-only file's [imu]); the session is "
        "[bus.imu_driver], else a peer that connects to the daemon. A hardware bridge reads it with [can.imu] "
        "source = \"bus\". See docs/imu.md; "
        "`python -m hw_bridge.imu_emulated --pty` is a device to try it on. Exits 1 if the run published no "
        "samples or had no fresh one for more than half of it.",
    )
    add_config_argument(p, "configs/a1_hw.toml")
    p.add_argument("--port", help="serial device or pyserial URL (default: the IMU table's port)")
    p.add_argument("--baud", type=positive_int, help="baud rate (default: the IMU table's baud)")
    p.add_argument("--duration", type=positive_float, help="seconds to run (default: until Ctrl-C)")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    robot_id, cfg, session = driver_settings(args.config, port=args.port, baud=args.baud)
    from bus.zenoh_transport import ZenohTransport

    with ZenohTransport(session) as transport:
        r = run_imu_driver(cfg, transport, robot_id, duration_s=args.duration)
    s = r["stats"]
    print(f"locokit imu-driver: {r['published']} samples to {r['key']} in {r['duration_s']:.1f} s; dropped "
          f"non-finite {r['nonfinite']}, stale {r['stale']}; none fresh for {r['silent_s']:.1f} s; checksum "
          f"errors {s['checksum_errors']}, malformed {s['malformed']}, quaternion flagged invalid "
          f"{s['quat_invalid']}, bytes skipped {s['discarded_bytes']}, port errors {s['io_errors']}", flush=True)
    if r["failure"]:
        print(f"locokit imu-driver: failed: {r['failure']}", file=sys.stderr)
        return 1
    return 0
