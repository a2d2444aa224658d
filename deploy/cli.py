"""`locokit <command>`: dispatches to one module per command; the one place errors become exit codes."""

from __future__ import annotations

import importlib
import logging
import os
import signal
import sys

from bus.errors import LocokitError

COMMANDS = {
    "run": ("deploy.commands.run", "the daemon: run a robot config in lockstep or real time"),
    "sim": ("deploy.commands.sim", "the MuJoCo bridge as its own real-time process on the bus"),
    "emulate-can": ("deploy.commands.emulate_can", "the CAN emulator: MuJoCo behind MIT-mode motors on CAN buses"),
    "train-policy": ("deploy.commands.train_policy", "train a walking policy with PPO and export it"),
    "train-adversary": ("deploy.commands.train_adversary", "train an adversary (PPO + Lipschitz) against a policy"),
    "eval-adversary": ("deploy.commands.eval_adversary", "an adversary on its training physics: falls, smoothness"),
    "robustify": ("deploy.commands.robustify", "finetune a policy against a frozen adversary and export it"),
    "screen-pushes": ("deploy.commands.screen_pushes", "the daemon's push trials, thousands at once in the batch env"),
    "export-policy": ("deploy.commands.export_policy", "export a training checkpoint with its contract"),
    "eval-policy": ("deploy.commands.eval_policy", "walk, tracking and push trials of a policy in the daemon"),
    "eval-estimator": ("deploy.commands.eval_estimator", "the ekf estimate against the sim's truth while walking"),
    "eval-watchdog": ("deploy.commands.eval_watchdog", "false trips and caught falls of the watchdog's thresholds"),
    "console": ("deploy.commands.console", "the operator console: status, e-stop, modes and twist from a terminal"),
    "compare": ("deploy.commands.compare", "compare two logged runs: align, metrics, plots, an HTML report"),
    "campaign": ("deploy.commands.campaign", "seeded attack episodes in lockstep: fall rate, time to fall, verdicts"),
    "attack": ("deploy.commands.attack", "publish an attack source (st1..st4, replay, learned) on the bus"),
    "replay": ("deploy.commands.replay", "re-run a logged run in lockstep simulation, to a new log"),
    "record": ("deploy.commands.record", "record every message on a robot's bus to MCAP (its own process)"),
    "log": ("deploy.commands.log", "log info (topics, events) and log recover (a cut MCAP made valid)"),
    "imu-driver": ("deploy.commands.imu_driver", "a serial MIP IMU published as ImuSample on the bus"),
}


def _usage() -> str:
    lines = ["usage: locokit <command> [options]    (locokit <command> --help for each)", "", "commands:"]
    lines += [f"  {name:<14} {doc}" for name, (_, doc) in COMMANDS.items()]
    return "\n".join(lines)


def _terminate_as_interrupt(signum: int, frame: object) -> None:
    # SIGTERM (a supervisor, `kill`) takes the same clean path as Ctrl-C: damp, close, report.
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"locokit: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    try:
        return importlib.import_module(COMMANDS[name][0]).main(rest)
    except LocokitError as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:   # Ctrl-C or SIGTERM outside a daemon's loop (which damps and reports it itself)
        print(f"locokit {name}: interrupted (Ctrl-C or SIGTERM)", file=sys.stderr)
        return 128 + signal.SIGINT
    except BrokenPipeError:   # whoever read our output stopped (`locokit log info … | head`): as SIGPIPE would end us
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # so the exit's flush does not raise again
        return 128 + signal.SIGPIPE


if __name__ == "__main__":
    sys.exit(main())
