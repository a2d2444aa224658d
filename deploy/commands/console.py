"""`locokit console`: the operator console, a terminal UI over the bus."""

from __future__ import annotations

import argparse
import getpass
import os
import socket

from bus.errors import ConfigError
from deploy.commands import add_config_argument, positive_float
from deploy.config import load_run_config
from deploy.console.app import run_console
from deploy.console.link import LinkOptions

KEYS = """\
keys (also shown at the bottom of the screen):
  space        E-STOP: ask the daemon for damp (latched until a reset); works in every state,
               during prompts and for a watcher too; zeroes the twist target and the ramp
  r            reset out of damp (asks y to confirm; any other key cancels)
  s / w        stand / walk
  a            arm (asks y) / disarm the attack
  up / down    twist target vx +/-0.1 m/s        left / right  yaw rate +/-0.2 rad/s (left = +)
  z / c        twist target vy +/-0.1 m/s (z = left)           x  zero the target
  o            take over from the console in charge (asks y)
  q            quit (asks y if this console is the operator and the robot stands or walks)

Only the operator (the console the daemon's Status names) sends mode, twist and attack requests;
any other console watches and may only e-stop or take over. The console claims control at start
when nobody has it. Its heartbeat runs on its own thread at --heartbeat-hz; the daemon damps the
robot when the operator's heartbeat is older than 250 ms (console killed, stopped, link lost).

NOT A SAFETY-RATED E-STOP: space is a request over the network to software. Keep a hardware
emergency stop within reach of anyone near a real robot. See docs/console.md.
"""


def default_console_id() -> str:
    return f"{getpass.getuser()}@{socket.gethostname()}:{os.getpid()}"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit console",
        description="The operator console: shows the daemon's status and events for the config's robot and sends "
        "e-stop, mode, twist and attack requests from the keyboard (and optionally a gamepad). Works in a plain "
        "terminal and over SSH, no mouse needed. Endpoints: the config's [bus.console].",
        epilog=KEYS, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_argument(p)
    p.add_argument("--policy", help="policy contract whose command ranges limit the twist; overrides [daemon] "
                   "policy (give the one the daemon runs)")
    p.add_argument("--id", dest="console_id", default=None,
                   help="this console's name on the bus (default user@host:pid)")
    p.add_argument("--heartbeat-hz", type=positive_float, default=20.0,
                   help="heartbeat and twist publish rate, 10..200 Hz (default 20)")
    p.add_argument("--max-accel", type=positive_float, default=0.5,
                   help="how fast the sent vx/vy follow the target, m/s^2 (default 0.5)")
    p.add_argument("--max-yaw-accel", type=positive_float, default=1.0,
                   help="how fast the sent yaw rate follows the target, rad/s^2 (default 1.0)")
    p.add_argument("--gamepad", metavar="DEV",
                   help="an evdev gamepad, /dev/input/eventN or 'auto'; hold BTN_TR (right shoulder) to run, "
                   "BTN_EAST e-stops, BTN_SOUTH stands, BTN_NORTH walks; releasing BTN_TR while walking or "
                   "unplugging the pad e-stops")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.gamepad is not None and not args.gamepad.strip():   # an empty "$PAD": the UI without its dead-man
        raise ConfigError("--gamepad: expected a device (/dev/input/eventN) or 'auto', got ''; leave it out for "
                          "the keyboard only")
    cfg = load_run_config(args.config, policy=args.policy)
    options = LinkOptions(heartbeat_hz=args.heartbeat_hz, max_accel_mps2=args.max_accel,
                          max_yaw_accel_radps2=args.max_yaw_accel)
    console_id = default_console_id() if args.console_id is None else args.console_id
    run_console(cfg, console_id, options, gamepad_path=args.gamepad)
    return 0
