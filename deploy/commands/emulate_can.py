"""`locokit emulate-can`: the robot behind the CAN bridge, MuJoCo physics answering MIT frames."""

from __future__ import annotations

import argparse
import dataclasses

from bus.errors import ConfigError
from deploy.commands import add_config_argument, count, output_file, positive_float, write_json
from deploy.config import load_run_config


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit emulate-can",
        description="Emulate the robot of a CAN run config (e.g. configs/a1_hw.toml): each [can.motors] entry answers "
        "MIT frames on its bus with its state from before the frame, with the firmware's modes and timeout and each "
        "frame's wire time at the bus bitrate; the physics is the sim bridge's MuJoCo model at 1 kHz on the wall "
        "clock. Publishes locokit/<robot>/imu (ImuSample) and /truth (GroundTruth) from the config's [bus.sim] "
        "session. The robot is held at its default pose until a motor is commanded with stiffness "
        "(docs/hardware.md).",
    )
    add_config_argument(p, "configs/a1_hw.toml")
    p.add_argument("--duration", type=positive_float, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--seed", type=count, default=0, help="seed of the IMU noise (default 0)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, KIND:TARGET[=PARAM][@START[+DURATION]] with KIND drop, delay (PARAM ms), "
                   "duplicate, corrupt, wrong_id, silent (a joint) or busoff (a bus); START: seconds after the motors "
                   "were enabled (none: from the start). Repeatable; e.g. --fault silent:FR_calf_joint@10")
    p.add_argument("--release", choices=("on-stiffness", "at-start"), default="on-stiffness",
                   help="when physics starts: when a motor is first commanded with stiffness (default), or at once "
                   "(the robot drops limp)")
    p.add_argument("--imu-rate-hz", type=positive_float, default=None,
                   help="IMU and truth publishing rate (default: [can.imu] rate_hz)")
    p.add_argument("--report-json", type=output_file, help="write the emulator's report here")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_run_config(args.config)
    if args.imu_rate_hz is not None and cfg.can is not None:
        try:   # the [can.imu] checks: a rate the bridge's stale timeout allows, one the emulator can send
            dataclasses.replace(cfg.can.imu, rate_hz=args.imu_rate_hz)
        except ValueError as exc:
            raise ConfigError(f"--imu-rate-hz {args.imu_rate_hz:g}: with {args.config} [can.imu]: {exc}") from None
    from hw_bridge.emulator import run_emulator

    report = run_emulator(cfg, faults=args.fault, seed=args.seed, duration_s=args.duration,
                          release=args.release.replace("-", "_"), imu_rate_hz=args.imu_rate_hz)
    if args.report_json:
        write_json(args.report_json, report.as_dict())
    r = report
    print(f"locokit emulate-can: {r.steps} physics steps, {r.sim_time_s:.2f} s simulated "
          f"({r.real_time_factor:.3f}x real time after release, {r.skipped_steps} skipped); "
          f"frames in {sum(r.frames_received.values())}, replies out {sum(r.replies_sent.values())}; "
          f"fell: {r.fell}" + (f" at {r.fall_time_s:.2f} s" if r.fell else "")
          + f"; walked {r.distance_x_m:+.2f} m in x; min base height {r.min_base_height_m or 0.0:.3f} m; "
          f"{r.firmware_timeouts} firmware timeouts")
    return 0
