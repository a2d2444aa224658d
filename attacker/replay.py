"""The `replay` source: the attack frames of an MCAP log, proposed again on their own schedule.

It reads the channel `locokit/<robot_id>/attack` (what senders proposed) or, if the log has none,
`locokit/<robot_id>/attack/applied` (what the daemon applied, after its envelope). Frames are
taken in log-time order and their times made relative to the first, so t = 0 of the replay is
the first logged frame. Between frames the newest one holds; a frame that was not armed proposes
zero, and so does a gap longer than the envelope's `expiry_s` (the daemon would have let the
attack expire), which includes everything from `expiry_s` after the last frame on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC

from attacker.envelope import AttackVector, EnvelopeConfig
from attacker.observation import AttackObservation
from attacker.sources import load_path, spaces_of
from bus.codec import decode
from bus.errors import ConfigError, DecodeError
from bus.messages import AttackFrame
from bus.topics import PREFIX

CHANNELS = ("attack", "attack/applied")   # in order of preference
MAGIC = MCAP0_MAGIC   # how an MCAP file begins and ends


def _attack_channels(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """(log time ns, payload) per attack channel of the log, keyed by bus key."""
    found: dict[str, list[tuple[int, bytes]]] = {}
    try:
        with path.open("rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
                parts = channel.topic.split("/", 2)
                if len(parts) == 3 and parts[0] == PREFIX and parts[2] in CHANNELS:
                    found.setdefault(channel.topic, []).append((message.log_time, bytes(message.data)))
    except Exception as exc:  # mcap raises its own types for a damaged or cut file, some with no message
        raise ConfigError(f"replay log {path}: {_unreadable(path, exc)}") from None
    return found


def _unreadable(path: Path, exc: Exception) -> str:
    """Why mcap could not read `path`, in words: its exceptions say little (EndOfFile has no message at all)."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(len(MAGIC))
        fh.seek(max(0, size - len(MAGIC)))
        tail = fh.read(len(MAGIC))
    if size == 0:
        return "expected an MCAP log, got an empty file (0 bytes)"
    if head != MAGIC:
        return f"not an MCAP file: expected the magic bytes {MAGIC.hex(' ')}, got {head.hex(' ')}"
    if size < 2 * len(MAGIC) or tail != MAGIC:
        return (f"expected an MCAP log that ends with its footer, got {size} bytes that end without one: the file "
                "was cut (its writer did not finish); `locokit log recover` repairs a cut log")
    return (f"cannot read it as MCAP ({type(exc).__name__}{f': {exc}' if str(exc) else ''}); a damaged log's "
            "readable part can be saved with `locokit log recover`")


def _pick(path: Path, found: dict[str, list], robot_id: str | None) -> str:
    robots = sorted({k.split("/")[1] for k in found})
    if robot_id is None:
        if len(robots) != 1:
            raise ConfigError(f"replay log {path}: expected attack frames of one robot, got {robots or 'none'} "
                              "(channels locokit/<robot_id>/attack or .../attack/applied); give robot_id=")
        robot_id = robots[0]
    for name in CHANNELS:
        if (key := f"{PREFIX}/{robot_id}/{name}") in found:
            return key
    raise ConfigError(f"replay log {path}: expected a channel {PREFIX}/{robot_id}/attack or .../attack/applied, "
                      f"got attack frames only for {robots or 'no robot'}")


class Replay:
    """Replays `log`'s attack frames of `robot_id` (default: the only robot in the log)."""

    name = "replay"
    observes = False

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, log: Any = None,
                 robot_id: str | None = None) -> None:
        if log is None:
            raise ValueError("log: expected the MCAP log to replay (`locokit attack --log FILE`, `run --attack-set "
                             "log=FILE`, `campaign --set log=FILE`)")
        path = load_path(log, "log")
        found = _attack_channels(path)
        self.key = _pick(path, found, robot_id)
        rows = sorted(found[self.key], key=lambda r: r[0])
        flats, armed = [], []
        for i, (_, payload) in enumerate(rows):
            try:
                frame = decode(AttackFrame, payload)
            except DecodeError as exc:
                raise ConfigError(f"replay log {path}: {self.key} message {i}: {exc}") from None
            flats.append(AttackVector(frame.command, frame.orientation_error, frame.base_force,
                                      frame.foot_forces).flat())
            armed.append(frame.armed)
        self.times_s = (np.array([r[0] for r in rows], dtype=np.int64) - rows[0][0]) * 1e-9
        # an unarmed frame proposes nothing; a non-finite value stays, for the daemon's envelope to count
        self.values = np.where(np.array(armed)[:, None], np.array(flats), 0.0)
        if not np.any(np.nan_to_num(self.values, nan=1.0)):   # a campaign of it would report "0 falls" for nothing
            raise ConfigError(f"replay log {path}: {self.key} holds no armed attack frame with a value ({len(rows)} "
                              "frames, all unarmed or zero): nothing to replay (was the run attacked?)")
        self.expiry_s = limits.expiry_s
        self.spaces = spaces_of(AttackVector.from_flat(np.nan_to_num(np.abs(self.values)).max(axis=0)))

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def propose(self, t: float, obs: AttackObservation | None) -> AttackVector:
        i = int(np.searchsorted(self.times_s, t + 1e-9, side="right")) - 1
        if i < 0 or t - self.times_s[i] > self.expiry_s:
            return AttackVector()
        return AttackVector.from_flat(self.values[i])
