"""A locokit MCAP log as per-topic arrays: what the comparison and `locokit log info` read.

Per-tick topics are parsed with orjson and only the fields used here are kept: the full
`codec.decode` validates every field and costs ~10x more (26 µs against 2.5 µs a sensor
frame), which is most of the 10 s budget on two 10-minute logs. Events are few and go
through `codec.decode`. Times are the MCAP log time (the recorder's clock, one clock for
every topic of a file), in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.records import Channel, Metadata, Schema

from bus import codec, topics
from bus.errors import ConfigError, DecodeError
from bus.messages import Event
from bus.records import describe
from deploy.mcap_scan import McapScan, ProgressFn, RawMessage, ScanEnd

# topic -> fields kept (arrays of floats unless named in _TEXT_FIELDS)
PER_TICK_FIELDS: dict[str, tuple[str, ...]] = {
    "sensors": ("q", "dq", "tau"),
    "state": ("base_quat", "base_lin_vel_body", "base_ang_vel_body", "base_pos"),
    "status": ("mode",),
    "twist": ("vx", "vy", "wz"),
    "tick": ("mode", "command"),  # the daemon's per-tick record (logged runs): command after the policy's ranges
}
_TEXT_FIELDS = frozenset({"mode"})
# The length of each array field ("joints": one per joint name); scalar and text fields are not listed.
_ARRAY_LENGTHS: dict[str, int | str] = {"q": "joints", "dq": "joints", "tau": "joints", "base_quat": 4,
                                        "base_lin_vel_body": 3, "base_ang_vel_body": 3, "base_pos": 3, "command": 3}
_NUMBER = frozenset({float, int, type(None)})   # JSON null: a non-finite value on the wire
_TICK_MAX = 2**62


@dataclass(frozen=True, slots=True)
class Series:
    """One topic: `t_s` (n,), `tick` (n,), and each kept field as an (n, ...) array."""

    t_s: np.ndarray
    tick: np.ndarray
    values: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t_s)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[name]


@dataclass(frozen=True, slots=True)
class LoggedEvent:
    t_s: float
    event: Event


@dataclass(frozen=True, slots=True)
class TopicStats:
    """Any channel of the file, locokit's or not: message count and first/last log time."""

    topic: str
    schema: str
    count: int
    first_s: float
    last_s: float

    @property
    def rate_hz(self) -> float | None:
        span = self.last_s - self.first_s
        return (self.count - 1) / span if self.count > 1 and span > 0 else None


@dataclass(slots=True)
class Malformed:
    """Messages of one topic dropped because they do not decode as that topic's message."""

    count: int = 0
    first_s: float = 0.0      # log time of the first one
    first_error: str = ""     # what was wrong with it

    def add(self, log_time: int, error: str) -> None:
        if not self.count:
            self.first_s, self.first_error = log_time * 1e-9, error
        self.count += 1


@dataclass(frozen=True, slots=True)
class RunLog:
    """What one log holds; `joint_names` orders the columns of sensors' q, dq, tau."""

    path: Path
    robot_id: str
    metadata: dict[str, Any]
    joint_names: tuple[str, ...]
    series: dict[str, Series]
    events: list[LoggedEvent]
    topics: list[TopicStats]
    end: ScanEnd
    other_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    malformed: dict[str, Malformed] = field(default_factory=dict)   # topic -> the messages dropped

    def damage(self) -> list[str]:
        """What was left out of this log, in words: damaged records skipped, malformed messages dropped."""
        out = [f"skipped a damaged {s}" for s in self.end.skipped]
        out += [f"dropped {m.count} malformed {topic} message{'s' if m.count > 1 else ''} (the first at "
                f"{m.first_s:.3f} s: {m.first_error})" for topic, m in sorted(self.malformed.items())]
        return out

    def topic(self, name: str) -> Series:
        """A per-tick topic; ConfigError naming the file when it holds none of it."""
        s = self.series.get(name)
        if s is None or len(s) == 0:
            raise ConfigError(f"{self.path}: expected messages on locokit/{self.robot_id}/{name}, got none "
                              f"(topics in the file: {sorted(t.topic for t in self.topics)})")
        return s


class _Collector:
    """Accumulates one per-tick topic; joint arrays are put in the first frame's joint order. A message that is
    not the topic's (not JSON, a field missing or of the wrong type or length, other joints) is dropped and
    counted in `malformed`, as the daemon's inboxes drop one on the bus: the rest of the log still reads."""

    def __init__(self, topic: str, path: Path) -> None:
        self.topic, self.path = topic, path
        self.t: list[int] = []
        self.tick: list[int] = []
        self.cols: dict[str, list[Any]] = {f: [] for f in PER_TICK_FIELDS[topic]}
        self.joint_names: tuple[str, ...] | None = None
        self.malformed = Malformed()
        self._orders: dict[tuple[str, ...], np.ndarray | None] = {}

    def _order(self, names: Any) -> np.ndarray | None:
        names = tuple(names) if isinstance(names, list) else names
        if names not in self._orders:
            if not isinstance(names, tuple) or not all(isinstance(n, str) for n in names):
                raise ValueError(f"joint_names: expected a list of names, got {names!r}")
            if self.joint_names is None:
                self.joint_names = names
            if sorted(names) != sorted(self.joint_names) or len(set(names)) != len(names):
                raise ValueError(f"joint_names: expected the joints {list(self.joint_names)}, got {list(names)}")
            index = {j: i for i, j in enumerate(names)}
            order = np.array([index[j] for j in self.joint_names])
            self._orders[names] = None if names == self.joint_names else order
        return self._orders[names]

    def _checked(self, name: str, v: Any, joints: int) -> Any:
        length = _ARRAY_LENGTHS.get(name)
        if name in _TEXT_FIELDS:
            ok = isinstance(v, str)
        elif length is None:
            ok = type(v) in _NUMBER
        else:
            n = joints if length == "joints" else length
            ok = type(v) is list and len(v) == n and all(type(x) in _NUMBER for x in v)
        if not ok:
            raise ValueError(f"{name}: expected {_expected(name, joints)}, got {describe(v)}")
        return v

    def add(self, log_time: int, payload: memoryview) -> None:
        try:
            d = orjson.loads(payload)
            if not isinstance(d, dict):
                raise ValueError(f"expected a JSON object, got {describe(d)}")
            tick = d["tick"]
            if type(tick) is not int or not 0 <= tick < _TICK_MAX:
                raise ValueError(f"tick: expected an integer >= 0, got {describe(tick)}")
            order = self._order(d["joint_names"]) if "joint_names" in d else None
            joints = len(self.joint_names) if "joint_names" in d and self.joint_names else 0
            values = [self._checked(f, d[f], joints) for f in self.cols]
        except orjson.JSONDecodeError as exc:
            self.malformed.add(log_time, f"not JSON ({exc})")
            return
        except KeyError as exc:
            self.malformed.add(log_time, f"missing {exc}")
            return
        except ValueError as exc:
            self.malformed.add(log_time, str(exc))
            return
        self.t.append(log_time)
        self.tick.append(tick)
        for name, v in zip(self.cols, values, strict=True):
            self.cols[name].append(v if order is None else [v[i] for i in order])

    def series(self) -> Series:
        # numpy turns JSON null (a non-finite value on the wire) into nan in float arrays
        t = np.array(self.t, dtype=np.int64)
        # a writer's clock that stepped back, or a merged file: the arrays are read in log-time order
        order = None if np.all(np.diff(t) >= 0) else np.argsort(t, kind="stable")
        values = {name: np.array(v, dtype=object if name in _TEXT_FIELDS else np.float64)
                  for name, v in self.cols.items()}
        tick = np.array(self.tick, dtype=np.int64)
        if order is not None:
            t, tick, values = t[order], tick[order], {k: v[order] for k, v in values.items()}
        return Series(t * 1e-9, tick, values)


def _expected(name: str, joints: int) -> str:
    if name in _TEXT_FIELDS:
        return "a string"
    length = _ARRAY_LENGTHS.get(name)
    if length is None:
        return "a number"
    return f"a list of {joints if length == 'joints' else length} numbers"



def _metadata_values(record: Metadata) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in record.metadata.items():
        try:  # the recorder writes each value as JSON text
            out[k] = orjson.loads(v)
        except orjson.JSONDecodeError:
            out[k] = v
    return out


def read_run(path: Path | str, *, robot_id: str | None = None, progress: ProgressFn | None = None) -> RunLog:
    """Read a locokit log (whole or cut short) into arrays.

    `robot_id` picks a robot when a file holds several; ConfigError names the file when it is
    missing, not MCAP, or holds no locokit topics.
    """
    scan = McapScan(path, progress=progress)
    path = scan.path
    schemas: dict[int, str] = {0: ""}
    channels: dict[int, Channel] = {}
    wanted: dict[int, _Collector | None] = {}   # channel id -> collector, None: counted only
    events: list[LoggedEvent] = []
    counts: dict[int, list[int]] = {}           # channel id -> [count, first ns, last ns]
    metadata: dict[str, Any] = {}
    other: dict[str, dict[str, str]] = {}
    collectors: dict[tuple[str, str], _Collector] = {}
    event_channels: dict[int, str] = {}
    bad_events: dict[str, Malformed] = {}       # robot id -> events dropped
    for rec in scan.records():
        if isinstance(rec, RawMessage):
            c = counts.get(rec.channel_id)
            if c is None:
                counts[rec.channel_id] = [1, rec.log_time, rec.log_time]
            else:   # min and max: log times need not be in order
                c[0] += 1
                c[1], c[2] = min(c[1], rec.log_time), max(c[2], rec.log_time)
            col = wanted.get(rec.channel_id)
            if col is not None:
                col.add(rec.log_time, rec.data)
            elif rec.channel_id in event_channels:
                try:
                    events.append(LoggedEvent(rec.log_time * 1e-9, codec.decode(Event, rec.data)))
                except DecodeError as exc:
                    bad_events.setdefault(event_channels[rec.channel_id], Malformed()).add(rec.log_time, str(exc))
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
            wanted[rec.id] = None
            try:
                rid, topic = topics.split_key(rec.topic)
            except ConfigError:
                continue  # not a locokit channel: counted, not read
            if robot_id is not None and rid != robot_id:
                continue
            if topic == "events":
                event_channels[rec.id] = rid
            elif topic in PER_TICK_FIELDS:
                wanted[rec.id] = collectors.setdefault((rid, topic), _Collector(topic, path))
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Metadata):
            if rec.name == "locokit":
                metadata = _metadata_values(rec)
            else:
                other[rec.name] = dict(rec.metadata)
    robots = sorted({rid for rid, _ in collectors} | set(event_channels.values()))
    if not robots:
        why = f"; reading stopped: {scan.end.stop_reason}" if scan.end.stop_reason else ""
        raise ConfigError(f"{path}: expected locokit channels (locokit/<robot_id>/<topic>), got "
                          f"{sorted(ch.topic for ch in channels.values()) or 'no channels'}{why}")
    if len(robots) > 1:
        raise ConfigError(f"{path}: holds the robots {robots}; pick one with robot_id")
    rid = robots[0]
    series = {topic: col.series() for (r, topic), col in collectors.items() if r == rid}
    sensors = collectors.get((rid, "sensors"))
    stats = [TopicStats(ch.topic, schemas.get(ch.schema_id, ""), counts[cid][0], counts[cid][1] * 1e-9,
                        counts[cid][2] * 1e-9) for cid, ch in channels.items() if cid in counts]
    malformed = {topic: col.malformed for (r, topic), col in collectors.items() if r == rid and col.malformed.count}
    if rid in bad_events:
        malformed["events"] = bad_events[rid]
    events.sort(key=lambda e: e.t_s)
    return RunLog(path=path, robot_id=rid, metadata=metadata,
                  joint_names=sensors.joint_names if sensors and sensors.joint_names else (),
                  series=series, events=events, topics=stats, end=scan.end,
                  other_metadata=other, malformed=malformed)
