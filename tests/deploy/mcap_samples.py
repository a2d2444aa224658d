"""Small logs for the comparison and log-tool tests: short lockstep runs, and rewrites of them."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import orjson
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from bus import codec
from bus.messages import Event
from deploy.config import load_run_config
from deploy.runner import run_daemon

ROOT = Path(__file__).resolve().parents[2]
PERIOD_NS = 20_000_000


def lockstep_log(path: Path, *, seed: int = 0, duration_s: float = 4.0,
                 twist: tuple[float, float, float] = (0.4, 0.0, 0.0)) -> Path:
    """A walking A1 run: 2 s of stand ramp, then walk with `twist`."""
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    run_daemon(cfg, lockstep=True, duration_s=duration_s, seed=seed, twist=twist, log_path=path)
    return path


def read_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time ns, payload) of every message, in file order."""
    with path.open("rb") as fh:
        messages = make_reader(fh).iter_messages(log_time_order=False)
        return [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in messages]


def _stamp(stamp: dict, shift_s: float) -> dict:
    ns = stamp["sec"] * 1_000_000_000 + stamp["nsec"] + round(shift_s * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _shifted(payload: bytes, shift_s: float) -> bytes:
    """The payload's own times moved: `t` (locokit messages), `timestamp` (Foxglove's)."""
    d = orjson.loads(payload)
    if "t" in d:
        d["t"] = d["t"] + shift_s
    if "timestamp" in d:
        d["timestamp"] = _stamp(d["timestamp"], shift_s)
    for tf in d.get("transforms", ()):
        tf["timestamp"] = _stamp(tf["timestamp"], shift_s)
    return orjson.dumps(d)


def rewrite_log(src: Path, dst: Path, *, shift_ticks: int = 0, extra_events: Iterable[Event] = ()) -> Path:
    """`src` delayed by shift_ticks periods (log times and payload `t`), its first tick's frames repeated to fill
    the start, so B at t + shift shows what A showed at t; `extra_events` are added at their own `t`."""
    shift_ns = shift_ticks * PERIOD_NS
    with src.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = [(ch.id, m) for _, ch, m in reader.iter_messages()]
    with dst.open("wb") as out:
        w = Writer(out, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="locokit-test")
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0))
                    for cid, c in summary.channels.items()}
        events = next(cid for cid, c in summary.channels.items() if c.topic.endswith("/events"))
        for name, data in meta:
            w.add_metadata(name, data)
        first = [(cid, m) for cid, m in messages if m.log_time == messages[0][1].log_time and cid != events]
        timeline = [(k * PERIOD_NS, cid, _shifted(m.data, k * PERIOD_NS * 1e-9 - m.log_time * 1e-9))
                    for k in range(shift_ticks) for cid, m in first]
        timeline += [(m.log_time + shift_ns, cid, _shifted(m.data, shift_ns * 1e-9) if shift_ticks else m.data)
                     for cid, m in messages]
        timeline += [(round(e.t * 1e9), events, codec.encode(e)) for e in extra_events]
        timeline.sort(key=lambda x: x[0])  # stable: a tick's messages keep their order
        for seq, (t, cid, data) in enumerate(timeline):
            w.add_message(channels[cid], log_time=t, data=data, publish_time=t, sequence=seq)
        w.finish()
    return dst



Message = tuple[str, int, bytes]   # (topic, log time ns, payload)


def edit_log(src: Path, dst: Path, *, metadata: dict[str, str | None] | None = None,
             messages: Callable[[list[Message]], list[Message]] | None = None,
             compression: CompressionType = CompressionType.ZSTD) -> Path:
    """`src` written again to `dst`: the damaged files a fuzzer makes. `metadata`: raw text per field of the
    `locokit` record (None removes the field); `messages`: takes every message in file order, returns what to
    write, in the order to write it."""
    with src.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        rows = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages(log_time_order=False)]
    if messages is not None:
        rows = messages(rows)
    with dst.open("wb") as out:
        w = Writer(out, chunk_size=256 * 1024, compression=compression)
        w.start(profile="", library="locokit-test")
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {c.topic: w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0))
                    for c in summary.channels.values()}
        for name, data in meta:
            if name == "locokit" and metadata:
                data = {k: v for k, v in {**data, **metadata}.items() if v is not None}
            w.add_metadata(name, data)
        for topic in dict.fromkeys(topic for topic, _, _ in rows):
            if topic not in channels:  # a topic the edit adds: schemaless json, as another sender's would be
                channels[topic] = w.register_channel(topic, "json", 0)
        for seq, (topic, t, data) in enumerate(rows):
            w.add_message(channels[topic], log_time=t, data=data, publish_time=t, sequence=seq)
        w.finish()
    return dst


def on_topic(name: str) -> Callable[[str], bool]:
    """A test for `locokit/<robot_id>/<name>` keys."""
    return lambda topic: topic.split("/", 2)[-1] == name


Mutate = Callable[[str, int, int, bytes], list[tuple[int, bytes]]]


def mutated_log(src: Path, dst: Path, mutate: Mutate, *,
                compression: CompressionType = CompressionType.ZSTD) -> Path:
    """`src` rewritten message by message: `mutate(topic, index on its topic, log time ns, payload)` gives the
    (log time, payload) pairs written in its place (none drops it, several add some)."""
    def each(rows: list[Message]) -> list[Message]:
        seen: dict[str, int] = {}
        out: list[Message] = []
        for topic, t, data in rows:
            index = seen[topic] = seen.get(topic, -1) + 1
            out += [(topic, t2, d2) for t2, d2 in mutate(topic, index, t, data)]
        return out

    return edit_log(src, dst, messages=each, compression=compression)
