"""`locokit log info` and `locokit log recover`: summarise a log, rewrite a cut one as a valid MCAP.

Both read forwards (deploy.mcap_scan), so a file whose writer was killed, with no summary or
footer, is summarised and recovered up to where it was cut.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, BinaryIO

from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.writer import CompressionType, Writer

from bus.errors import ConfigError
from deploy.log_reader import read_run
from deploy.mcap_scan import McapScan, ProgressFn, RawMessage

RECOVER_CHUNK_BYTES = 256 * 1024  # as the recorder writes (deploy.mcap_log)


def log_info(path: Path | str, *, progress: ProgressFn | None = None) -> dict[str, Any]:
    """Topics (count, rate), duration, events and the run's metadata of a log, whole or cut."""
    run = read_run(path, progress=progress)
    first = min((t.first_s for t in run.topics), default=0.0)
    last = max((t.last_s for t in run.topics), default=0.0)
    md = run.metadata
    config = md.get("config") if isinstance(md.get("config"), dict) else {}
    return {
        "path": str(run.path), "bytes": run.end.total_bytes, "complete": run.end.complete,
        "stop_reason": run.end.stop_reason, "bytes_read": run.end.bytes_read, "skipped": list(run.end.skipped),
        "malformed": {topic: {"count": m.count, "first_s": m.first_s, "first_error": m.first_error}
                      for topic, m in sorted(run.malformed.items())},
        "robot_id": run.robot_id, "start_s": first, "end_s": last, "duration_s": last - first,
        "messages": sum(t.count for t in run.topics),
        "topics": [{"topic": t.topic, "schema": t.schema, "count": t.count, "rate_hz": t.rate_hz,
                    "first_s": t.first_s, "last_s": t.last_s} for t in sorted(run.topics, key=lambda t: t.topic)],
        "events": [{"t_s": e.t_s, "kind": e.event.kind, "rule": e.event.rule, "detail": e.event.detail}
                   for e in run.events],
        "metadata": {
            # older logs carry the robot and config path only inside the resolved config
            "config": md.get("config_path") or config.get("path"),
            "robot": md.get("robot") if isinstance(md.get("robot"), str) else (config.get("robot") or {}).get("name"),
            "bridge": md.get("bridge"), "estimator": md.get("estimator"), "locokit_version": md.get("locokit_version"),
            "seed": md.get("seed"), "lockstep": md.get("lockstep"), "mode": md.get("mode"), "twist": md.get("twist"),
            "policy_sha256": md.get("policy_sha256"), "other_records": sorted(run.other_metadata),
        },
    }


def default_recovered_path(src: Path) -> Path:
    return src.with_name(f"{src.stem}.recovered{src.suffix or '.mcap'}")


def recover_log(src: Path | str, dst: Path | str | None = None, *,
                progress: ProgressFn | None = None) -> dict[str, Any]:
    """Rewrite every readable record of `src` (schemas, channels, metadata, attachments, messages) to `dst`.

    dst defaults to `<src stem>.recovered.mcap` beside it. A message whose channel record was
    lost is dropped and counted in `orphaned`.
    """
    src = Path(src)
    dst = default_recovered_path(src) if dst is None else Path(dst)
    if dst.resolve() == src.resolve():
        raise ConfigError(f"log recover: expected an output other than the input, got {dst} for both")
    if dst.is_dir():
        raise ConfigError(f"log recover: the output {dst} is a folder; expected a file name")
    if not dst.parent.is_dir():
        raise ConfigError(f"log recover: the output's folder {dst.parent} does not exist")
    scan = McapScan(src, progress=progress)
    tmp = dst.with_name(dst.name + ".part")  # a failed recovery leaves no file that looks whole
    try:
        with tmp.open("wb") as fh:
            counts, orphaned, first, last = _rewrite(scan, fh)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(dst)
    return {
        "input": str(src), "output": str(dst), "input_complete": scan.end.complete,
        "stop_reason": scan.end.stop_reason, "bytes_read": scan.end.bytes_read, "bytes": scan.end.total_bytes,
        "skipped": list(scan.end.skipped),
        "messages": sum(counts.values()), "orphaned": orphaned, "topics": dict(sorted(counts.items())),
        "start_s": first * 1e-9 if first is not None else None, "end_s": last * 1e-9 if last is not None else None,
    }


def _rewrite(scan: McapScan, fh: BinaryIO) -> tuple[dict[str, int], int, int | None, int | None]:
    """Every readable record of `scan` into `fh`; (messages per topic, orphaned, first and last log time)."""
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    topic_of: dict[int, str] = {}
    counts: dict[str, int] = {}
    orphaned = 0
    first = last = None
    writer = Writer(fh, chunk_size=RECOVER_CHUNK_BYTES, compression=CompressionType.ZSTD)
    started = False
    for rec in scan.records():
        if not started:
            header = rec if isinstance(rec, Header) else Header(profile="", library="")
            writer.start(profile=header.profile, library=header.library or "locokit log recover")
            started = True
            if isinstance(rec, Header):
                continue
        if isinstance(rec, RawMessage):
            channel = channel_ids.get(rec.channel_id)
            if channel is None:
                orphaned += 1
                continue
            writer.add_message(channel_id=channel, log_time=rec.log_time, data=bytes(rec.data),
                               publish_time=rec.publish_time, sequence=rec.sequence)
            topic = topic_of[rec.channel_id]
            counts[topic] = counts.get(topic, 0) + 1
            first = rec.log_time if first is None else min(first, rec.log_time)
            last = rec.log_time if last is None else max(last, rec.log_time)
        elif isinstance(rec, Schema):
            if rec.id not in schema_ids:
                schema_ids[rec.id] = writer.register_schema(name=rec.name, encoding=rec.encoding, data=rec.data)
        elif isinstance(rec, Channel):
            if rec.id not in channel_ids:
                channel_ids[rec.id] = writer.register_channel(
                    topic=rec.topic, message_encoding=rec.message_encoding,
                    schema_id=schema_ids.get(rec.schema_id, 0), metadata=dict(rec.metadata))
                topic_of[rec.id] = rec.topic
        elif isinstance(rec, Metadata):
            writer.add_metadata(rec.name, dict(rec.metadata))
        elif isinstance(rec, Attachment):
            writer.add_attachment(create_time=rec.create_time, log_time=rec.log_time, name=rec.name,
                                  media_type=rec.media_type, data=rec.data)
    if not started:
        writer.start(profile="", library="locokit log recover")
    writer.finish()
    return counts, orphaned, first, last
