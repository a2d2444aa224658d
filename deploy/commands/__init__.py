"""One module per `locokit` command; each `main(argv) -> int` parses and calls one library function."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from bus.errors import ConfigError


def add_config_argument(parser: argparse.ArgumentParser, example: str = "configs/a1_sim.toml") -> None:
    """The run config every command takes, named the same way everywhere; `example`: one the command takes."""
    parser.add_argument("--config", required=True, type=Path, help=f"run config, e.g. {example} (docs/config.md)")


def twist(text: str) -> tuple[float, float, float]:
    """An argparse type: VX,VY,WZ, three finite numbers (m/s, m/s, rad/s)."""
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise argparse.ArgumentTypeError(f"expected VX,VY,WZ (three finite numbers, m/s m/s rad/s), got {text!r}")
    return parts  # type: ignore[return-value]


# Numeric flags are checked as they are parsed, so that a count or a time that cannot be meant is refused with
# argparse's "argument --flag: ..." and exit status 2, before anything is loaded or run.

# No time, rate, scale or limit a command takes comes near this (1e9 s is 32 years), and past it a finite number
# overflows what is made of it: a count of ticks, the span of a random draw.
LARGEST = 1e9


def _number(text: str, kind: type, ok, expected: str):
    try:
        value = kind(text)
    except ValueError:
        value = None
    if value is None or not math.isfinite(value) or not ok(value) or (kind is float and value > LARGEST):
        raise argparse.ArgumentTypeError(f"expected {expected}{f' and <= {LARGEST:g}' if kind is float else ''}, "
                                         f"got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1 (trials, environments, iterations, worker processes)."""
    return _number(text, int, lambda v: v >= 1, "an integer >= 1")


def count(text: str) -> int:
    """An argparse type: an integer >= 0 (a number of trials that may be none; a seed)."""
    return _number(text, int, lambda v: v >= 0, "an integer >= 0")


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0 (durations, rates, limits)."""
    return _number(text, float, lambda v: v > 0, "a finite number > 0")


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0 (scales, start times, tolerances)."""
    return _number(text, float, lambda v: v >= 0, "a finite number >= 0")


def output_file(text: str) -> Path:
    """An argparse type: a file to write at the end of a run, whose folder must exist now, so that a long run is
    refused at once rather than losing its results when it ends."""
    path = Path(text)
    if not path.parent.is_dir():
        found = "is a file, not a folder" if path.parent.exists() else "is no such directory"
        raise argparse.ArgumentTypeError(f"{str(path.parent)!r} {found} to write {text!r} in")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder; expected a file name")
    existed = path.exists()
    try:   # a folder that refuses the file (permissions, a read-only or virtual file system) is found now too
        with path.open("a"):
            pass
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot write {text!r}: {exc.strerror or exc}") from None
    if not existed:
        path.unlink()
    return path


def _strict(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def write_json(path: Path, value: Any, default: Any = None) -> None:
    """Write a command's results as strict JSON: a figure that is not a number (NaN, ±inf) is written as null,
    which every JSON reader accepts, where Python's default `NaN` is refused by most. `default` as json.dumps's."""
    text = json.dumps(_strict(value), indent=2, allow_nan=False, default=default) + "\n"
    try:
        path.write_text(text)
    except OSError as exc:   # a disk that filled during the run: say so, and keep the results in the message
        raise ConfigError(f"cannot write {path} ({exc.strerror or exc}); the results were:\n{text}") from None
