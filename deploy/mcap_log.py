"""Records every bus message under `locokit/<robot_id>/` to MCAP (json + jsonschema, zstd chunks).

`McapFile` writes the file: one channel per bus key, plus what Foxglove's 3D panel needs,
`foxglove.FrameTransforms` (world -> base, from each estimate) and `foxglove.JointStates` (from
each sensor frame) under `locokit/<robot_id>/foxglove/...`. Crash safety: the chunk in progress
is written out at least every `flush_interval_s` of wall time and of log time, so a killed
writer loses at most that much (`locokit log recover` makes the cut file valid again).

`McapRecorder` is the daemon's logger. Its tap only stamps each payload and hands a batch of
ticks (BATCH_S of log time), in one pipe write, to a writer process (`python -m deploy.mcap_log`)
that owns the `McapFile`, so the MCAP records, the Foxglove conversions and the compression run on another
core. Measured on the lockstep A1 walk: writing in the tap cost 137 µs per tick, and a writer
thread was slower still (it contends with the tick for the GIL). If the daemon is killed, the
writer still finishes the file with everything it was sent.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import select
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from time import perf_counter
from typing import Any, BinaryIO

import orjson
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from bus import codec, topics
from bus.errors import ConfigError

log = logging.getLogger("locokit.log")
FLUSH_INTERVAL_S = 0.5
# Ticks sent to the writer per pipe write, in log time: a write per tick cost the lockstep tick ~20 µs,
# and a daemon killed mid-batch loses at most this much (with the writer's flush: < 1 s in all).
BATCH_S = 0.1
CHUNK_BYTES = 256 * 1024
# Pipe frames: kind, key length, log time (ns), payload length; then the key and the payload.
_FRAME = struct.Struct("<BHqI")
_FRAME_HEAD, _FRAME_TAIL = struct.Struct("<BH"), struct.Struct("<qI")  # the same frame in two parts
_MESSAGE, _METADATA = 0, 1
PIPE_BYTES = 1 << 20        # the pipe's size (Linux F_SETPIPE_SZ; the default max): ~125 lockstep ticks
WRITER_POLL_S = 0.01
F_SETPIPE_SZ = 1031
# A writer that takes nothing from a full pipe for this long (stopped, hung, a disk that blocks) loses the log
# rather than stalling the daemon; what waits for it meanwhile is bounded too.
STALL_S = 2.0
MAX_PENDING_BYTES = 64 << 20
CLOSE_S = 30.0              # close(): for the last bytes to go in, and for the writer to finish the file

# Foxglove's own schemas, as its docs define them (docs.foxglove.dev/docs/sdk/schemas), recognised by name.
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
FOXGLOVE_SCHEMAS = {
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms", "type": "object",
        "properties": {"transforms": {"type": "array", "items": {
            "type": "object", "properties": {
                "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                "translation": _VEC3, "rotation": _QUAT}}}},
    },
    "foxglove.JointStates": {
        "title": "foxglove.JointStates", "type": "object",
        "properties": {"timestamp": _TIME, "joints": {"type": "array", "items": {
            "type": "object", "properties": {
                "name": {"type": "string"}, "position": {"type": "number"}, "velocity": {"type": "number"},
                "effort": {"type": "number"}}}}},
    },
}


def _stamp(t: float) -> dict[str, int]:
    ns = round(t * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def check_log_path(path: Path | str, flag: str) -> Path:
    """`path` if a new log may be written there: its folder exists, and it is not a folder or a file that is not
    an MCAP log (a config given as the log would be overwritten in silence). An older log is replaced."""
    path = Path(path)
    if not path.parent.is_dir():
        found = "is a file, not a folder" if path.parent.exists() else "is no such directory"
        raise ConfigError(f"{flag} {path}: {path.parent} {found}")
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: a folder; expected the log file's name")
    if path.is_file() and path.stat().st_size:
        with path.open("rb") as fh:
            head = fh.read(len(MCAP0_MAGIC))
        if head != MCAP0_MAGIC:
            raise ConfigError(f"{flag} {path}: an existing file that is not an MCAP log; it would be overwritten. "
                              "Expected a new file's name or an older log's")
    return path


class McapFile:
    """One MCAP log being written; `add(key, log_time_ns, payload)` per bus message. Not thread-safe."""

    def __init__(self, path: Path | str, *, robot_id: str, metadata: dict[str, Any], base_frame: str = "base",
                 flush_interval_s: float = FLUSH_INTERVAL_S) -> None:
        self.path = Path(path)
        try:
            self._fh = self.path.open("wb")
            self._writer = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library="locokit")
            self._writer.add_metadata("locokit", {k: orjson.dumps(v).decode() for k, v in metadata.items()})
            self._writer.flush()  # the header and metadata are on disk before the first message
        except OSError as exc:   # a full disk (/dev/full) fails at the first flush, not at the open
            raise ConfigError(f"log {self.path}: cannot write the file ({exc.strerror or exc})") from None
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._base_frame = base_frame
        self._keys = {name: topics.key(robot_id, name) for name in ("state", "sensors")}
        self._fox = {name: f"{topics.PREFIX}/{robot_id}/foxglove/{name}" for name in ("tf", "joint_states")}
        self._flush_interval_s = flush_interval_s
        self._flushed_wall = time.monotonic()
        self._flushed_log: int | None = None
        self.messages = 0
        self.flushes = 0
        self.foxglove_skipped = 0   # sensors / state messages too malformed to convert
        self._closed = False

    def add(self, key: str, log_time_ns: int, payload: bytes) -> None:
        self._write(key, log_time_ns, payload)
        convert = (self._foxglove_tf if key == self._keys["state"]
                   else self._foxglove_joints if key == self._keys["sensors"] else None)
        if convert is not None:
            try:
                convert(log_time_ns, payload)
            except (orjson.JSONDecodeError, KeyError, TypeError, ValueError, OverflowError) as exc:   # t = 1e300
                # A malformed message on the bus is recorded as it came, without its Foxglove twin;
                # it must not end the log.
                self.foxglove_skipped += 1
                if self.foxglove_skipped == 1:
                    log.warning("log %s: no Foxglove message for a malformed %s (%s: %s); recorded as is",
                                self.path, key, type(exc).__name__, exc)
        if self._flushed_log is None:
            self._flushed_log = log_time_ns
        if (log_time_ns - self._flushed_log) * 1e-9 >= self._flush_interval_s:
            self.flush()
            self._flushed_log = log_time_ns
        else:
            self.flush_if_due()

    def counts(self) -> dict[str, int]:
        """Messages written per channel, the Foxglove twins' included: they sum to `messages`."""
        return dict(self._seq)

    def flush_if_due(self) -> None:
        """Write the chunk in progress out if the last flush is `flush_interval_s` of wall time ago."""
        if time.monotonic() - self._flushed_wall >= self._flush_interval_s:
            self.flush()

    def flush(self) -> None:
        self._writer.flush()
        self._flushed_wall = time.monotonic()
        self.flushes += 1

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._fh.close()

    def _channel(self, key: str, schema_name: str | None) -> int:
        if schema_name is not None:
            schema_id = self._writer.register_schema(name=schema_name, encoding="jsonschema",
                                                     data=json.dumps(FOXGLOVE_SCHEMAS[schema_name]).encode())
        else:
            try:
                msg_type = topics.message_type(key)
            except ConfigError:  # a key outside the contract is still recorded, without a schema
                schema_id = 0
            else:
                schema_id = self._writer.register_schema(
                    name=f"locokit.{msg_type.__name__}", encoding=codec.SCHEMA_ENCODING,
                    data=codec.schema_bytes(msg_type))
        channel = self._writer.register_channel(topic=key, message_encoding=codec.ENCODING, schema_id=schema_id)
        self._channels[key] = channel
        self._seq[key] = 0
        return channel

    def _write(self, key: str, stamp: int, payload: bytes, schema_name: str | None = None) -> None:
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channel(key, schema_name)
        self._seq[key] += 1
        self._writer.add_message(channel_id=channel, log_time=stamp, publish_time=stamp, data=payload,
                                 sequence=self._seq[key])
        self.messages += 1

    def _foxglove_tf(self, stamp: int, payload: bytes) -> None:
        m = orjson.loads(payload)
        (x, y, z), (qw, qx, qy, qz) = m["base_pos"], m["base_quat"]
        tf = {"transforms": [{
            "timestamp": _stamp(m["t"]), "parent_frame_id": "world", "child_frame_id": self._base_frame,
            "translation": {"x": x, "y": y, "z": z}, "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}]}
        self._write(self._fox["tf"], stamp, orjson.dumps(tf), "foxglove.FrameTransforms")

    def _foxglove_joints(self, stamp: int, payload: bytes) -> None:
        m = orjson.loads(payload)
        joints = [{"name": n, "position": q, "velocity": v, "effort": e}
                  for n, q, v, e in zip(m["joint_names"], m["q"], m["dq"], m["tau"], strict=True)]
        self._write(self._fox["joint_states"], stamp, orjson.dumps({"timestamp": _stamp(m["t"]), "joints": joints}),
                    "foxglove.JointStates")


class McapRecorder:
    """The daemon's logger: taps a transport and feeds a writer process through a pipe."""

    def __init__(self, path: Path | str, *, transport, robot_id: str, now: Callable[[], float],
                 metadata: dict[str, Any], base_frame: str = "base", flag: str = "--log") -> None:
        """`flag`: the command's option that named `path`, for its errors."""
        self.path = check_log_path(path, flag)
        self._flag = flag
        config = orjson.dumps({"path": str(self.path), "robot_id": robot_id, "base_frame": base_frame})
        self._proc = subprocess.Popen([sys.executable, "-m", "deploy.mcap_log", config.decode()],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._pipe: BinaryIO = self._proc.stdin  # type: ignore[assignment]
        self._fd = self._pipe.fileno()
        with contextlib.suppress(OSError):  # not Linux, or above pipe-max-size: the default 64 KiB pipe
            fcntl.fcntl(self._fd, F_SETPIPE_SZ, PIPE_BYTES)
        # Never blocking the tap (the tick, in lockstep; a Zenoh thread, in real time): what the pipe cannot take
        # waits here, and a writer that stops reading for STALL_S has its log abandoned, not the daemon stalled.
        os.set_blocking(self._fd, False)
        self._pending = bytearray()
        self._stalled_since: float | None = None
        self.error = ""           # why the log is incomplete ('' while it is whole)
        self._now = now
        self._lock = threading.Lock()
        self._batch: list[bytes] = []
        self._closed = False
        self._end_key = topics.key(robot_id, "tick")
        self._heads: dict[str, tuple[bytes, bytes]] = {}  # per key: the frame's kind and key length, the key
        self._batch_ns = round(BATCH_S * 1e9)
        self._sent_stamp: int | None = None   # log time of the last pipe write
        self.messages = 0
        self.record_s = 0.0       # time spent in the tap, for the logging benchmark
        self._send(_METADATA, b"", 0, orjson.dumps(metadata))
        # Wait until the writer has the file open: a run must not start while its log cannot be written,
        # and the first ticks must not wait on a writer still importing.
        if self._proc.stdout.readline().strip() != b"ready":  # type: ignore[union-attr]
            raise ConfigError(f"{self._flag} {self.path}: the log writer did not start: {self._writer_error()}")
        transport.tap(f"{topics.PREFIX}/{robot_id}", self._record)

    def _record(self, key: str, payload: bytes) -> None:
        t0 = perf_counter()
        head = self._heads.get(key)
        if head is None:
            k = key.encode()
            head = self._heads[key] = (_FRAME_HEAD.pack(_MESSAGE, len(k)), k)
        stamp = int(self._now() * 1e9)
        with self._lock:
            if self._closed:
                return
            self._batch += (head[0], _FRAME_TAIL.pack(stamp, len(payload)), head[1], payload)
            self.messages += 1
            # The TickRecord is the tick's last message: a batch always ends with a whole tick.
            if key == self._end_key:
                if self._sent_stamp is None:
                    self._sent_stamp = stamp
                if stamp - self._sent_stamp >= self._batch_ns:
                    self._sent_stamp = stamp
                    self._write_batch()
            elif len(self._batch) > 4000:  # messages without ticks (a stalled loop): never hold many
                self._write_batch()
        self.record_s += perf_counter() - t0

    def _send(self, kind: int, key: bytes, stamp: int, payload: bytes) -> None:
        with self._lock:
            self._batch += (_FRAME.pack(kind, len(key), stamp, len(payload)), key, payload)
            self._write_batch()

    def _write_batch(self) -> None:
        self._pending += b"".join(self._batch)
        self._batch = []
        try:
            self._drain()
        except OSError:   # a broken pipe: the writer is gone
            self._stop(f"the log writer stopped: {self._writer_error()}")
            return
        if not self._pending:
            self._stalled_since = None
            return
        now = time.monotonic()
        if self._stalled_since is None:
            self._stalled_since = now
        elif now - self._stalled_since > STALL_S or len(self._pending) > MAX_PENDING_BYTES:
            self._proc.kill()   # stopped (SIGSTOP) or hung: it will not finish the file
            self._stop(f"the log writer stopped reading for {now - self._stalled_since:.1f} s; the log was abandoned "
                       f"there (`locokit log recover` repairs the file up to its cut)")

    def _drain(self) -> None:
        """Write what the pipe takes now, without waiting."""
        while self._pending:
            try:
                n = os.write(self._fd, self._pending)
            except BlockingIOError:
                return
            del self._pending[:n]

    def _stop(self, why: str) -> None:
        if not self._closed:
            self._closed = True
            self.error = why
            self._pending.clear()
            log.error("log %s: %s", self.path, why)

    def _writer_error(self) -> str:
        self._proc.stdin = None
        try:
            _, err = self._proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            return "no answer"
        return self._exit_reason(err)

    def _exit_reason(self, err: bytes) -> str:
        """Why the writer ended: its error's last line (a traceback's frames above it are the writer's), or how."""
        text = err.decode(errors="replace").strip()
        if not text:
            code = self._proc.returncode
            return f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        last = text.splitlines()[-1]
        return last.split(": ", 1)[1] if last.startswith("bus.errors.") and ": " in last else last[-2000:]

    def close(self) -> None:
        """Send what is left, let the writer finish the file, and wait for it; safe to call twice. A log that
        could not be finished says why in `error` (it does not raise: the run's summary must survive it)."""
        with self._lock:
            if not self._closed:
                if self._batch:
                    self._write_batch()
                end = time.monotonic() + CLOSE_S
                while self._pending and not self._closed and time.monotonic() < end:
                    try:
                        self._drain()
                    except OSError:
                        self._stop(f"the log writer stopped before the end: {self._writer_error()}")
                    select.select([], [self._fd], [], 0.05)
                if self._pending and not self._closed:
                    self._proc.kill()
                    self._stop(f"the log writer took none of the last {len(self._pending)} bytes in {CLOSE_S:g} s")
                self._closed = True
        with contextlib.suppress(OSError):
            self._pipe.close()
        self._proc.stdin = None  # closed above: communicate() must not flush it
        try:
            _, err = self._proc.communicate(timeout=CLOSE_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            _, err = self._proc.communicate()
            self.error = self.error or (f"the log writer did not finish the file in {CLOSE_S:g} s and was killed "
                                        "(`locokit log recover` repairs it)")
        if self._proc.returncode != 0 and not self.error:
            self.error = f"the log writer failed: {self._exit_reason(err)}"
        if self.error:
            log.error("log %s is incomplete: %s", self.path, self.error)


def _frames(buffer: bytearray):
    """Complete frames at the front of `buffer` as (kind, key, log_time_ns, payload); consumes them."""
    pos = 0
    while len(buffer) - pos >= _FRAME.size:
        kind, key_len, stamp, size = _FRAME.unpack_from(buffer, pos)
        end = pos + _FRAME.size + key_len + size
        if end > len(buffer):
            break
        start = pos + _FRAME.size
        yield kind, bytes(buffer[start:start + key_len]), stamp, bytes(buffer[start + key_len:end])
        pos = end
    del buffer[:pos]


def writer_main(config_json: str, fd: int) -> int:
    """The writer process: frames from pipe `fd` into an McapFile until the pipe closes.

    It reads every WRITER_POLL_S what has piled up rather than waking for every tick's write: a
    reader blocked on the pipe is woken, and run, by each write, which cost the daemon ~50 µs a tick.
    """
    config = orjson.loads(config_json)
    buffer, out = bytearray(), None
    try:
        while chunk := os.read(fd, PIPE_BYTES):
            buffer += chunk
            for kind, key, stamp, payload in _frames(buffer):
                if kind == _METADATA:
                    out = McapFile(config["path"], robot_id=config["robot_id"], metadata=orjson.loads(payload),
                                   base_frame=config["base_frame"])
                    sys.stdout.write("ready\n")
                    sys.stdout.flush()
                elif out is not None:
                    out.add(key.decode(), stamp, payload)
            time.sleep(WRITER_POLL_S)
    finally:  # end of the pipe (the daemon closed it, or died): what came whole is in the file
        if out is not None:
            out.close()
    return 0 if out is not None else 1


if __name__ == "__main__":
    os.nice(5)  # behind the daemon's tick, never ahead of it
    sys.exit(writer_main(sys.argv[1], sys.stdin.fileno()))
