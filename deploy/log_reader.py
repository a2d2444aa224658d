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

    def topic(self, name: str) -> Series:
        """A per-tick topic; ConfigError naming the file when it holds none of it."""
        s = self.series.get(name)
        if s is None or len(s) == 0:
            raise ConfigError(f"{self.path}: expected messages on locokit/{self.robot_id}/{name}, got none "
                              f"(topics in the file: {sorted(t.topic for t in self.topics)})")
        return s


class _Collector:
    """Accumulates one per-tick topic; joint arrays are put in the first frame's joint order."""

    def __init__(self, topic: str, path: Path) -> None:
        self.topic, self.path = topic, path
        self.t: list[int] = []
        self.tick: list[int] = []
        self.cols: dict[str, list[Any]] = {f: [] for f in PER_TICK_FIELDS[topic]}
        self.joint_names: tuple[str, ...] | None = None
        self._orders: dict[tuple[str, ...], np.ndarray | None] = {}

    def _order(self, names: tuple[str, ...]) -> np.ndarray | None:
        if names not in self._orders:
            if self.joint_names is None:
                self.joint_names = names
            if sorted(names) != sorted(self.joint_names):
                raise DecodeError(f"{self.path} {self.topic}: expected the joints {list(self.joint_names)}, "
                                  f"got {list(names)}")
            index = {j: i for i, j in enumerate(names)}
            order = np.array([index[j] for j in self.joint_names])
            self._orders[names] = None if names == self.joint_names else order
        return self._orders[names]

    def add(self, log_time: int, payload: memoryview) -> None:
        try:
            d = orjson.loads(payload)
            tick = d["tick"]
            values = [d[f] for f in self.cols]
        except (orjson.JSONDecodeError, KeyError, TypeError) as exc:
            raise DecodeError(f"{self.path} {self.topic} message at {log_time * 1e-9:.3f} s: expected a JSON "
                              f"object with tick and {list(self.cols)}, got an error: {exc!r}") from None
        order = self._order(tuple(d["joint_names"])) if "joint_names" in d else None
        self.t.append(log_time)
        self.tick.append(tick)
        for name, v in zip(self.cols, values, strict=True):
            self.cols[name].append(v if order is None else [v[i] for i in order])

    def series(self) -> Series:
        # numpy turns JSON null (a non-finite value on the wire) into nan in float arrays
        values = {name: np.array(v, dtype=object if name in _TEXT_FIELDS else np.float64)
                  for name, v in self.cols.items()}
        return Series(np.array(self.t, dtype=np.int64) * 1e-9, np.array(self.tick, dtype=np.int64), values)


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
    for rec in scan.records():
        if isinstance(rec, RawMessage):
            c = counts.get(rec.channel_id)
            if c is None:
                counts[rec.channel_id] = [1, rec.log_time, rec.log_time]
            else:
                c[0] += 1
                c[2] = rec.log_time
            col = wanted.get(rec.channel_id)
            if col is not None:
                col.add(rec.log_time, rec.data)
            elif rec.channel_id in event_channels:
                events.append(LoggedEvent(rec.log_time * 1e-9, _decode_event(path, rec)))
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
        raise ConfigError(f"{path}: expected locokit channels (locokit/<robot_id>/<topic>), got "
                          f"{sorted(ch.topic for ch in channels.values()) or 'no channels'}")
    if len(robots) > 1:
        raise ConfigError(f"{path}: holds the robots {robots}; pick one with robot_id")
    rid = robots[0]
    series = {topic: col.series() for (r, topic), col in collectors.items() if r == rid}
    sensors = collectors.get((rid, "sensors"))
    stats = [TopicStats(ch.topic, schemas.get(ch.schema_id, ""), counts[cid][0], counts[cid][1] * 1e-9,
                        counts[cid][2] * 1e-9) for cid, ch in channels.items() if cid in counts]
    return RunLog(path=path, robot_id=rid, metadata=metadata,
                  joint_names=sensors.joint_names if sensors and sensors.joint_names else (),
                  series=series, events=events, topics=stats, end=scan.end,
                  other_metadata=other)


def _decode_event(path: Path, rec: RawMessage) -> Event:
    try:
        return codec.decode(Event, rec.data)
    except DecodeError as exc:
        raise DecodeError(f"{path} event at {rec.log_time * 1e-9:.3f} s: {exc}") from None
