"""Reads an MCAP file's records forwards, up to the cut when the writer was killed mid-file.

A killed writer leaves no summary, no footer and usually a half-written chunk. `make_reader`
needs the footer, and mcap's `StreamReader` drops the half-written chunk whole; here the
top-level records are framed by hand (opcode, length) so that a short last chunk still gives
the complete records its zstd blocks hold. Records inside a chunk are framed the same way
rather than through `breakup_chunk`, which builds an object per message and takes about
twice as long on a 10-minute log (150 000 messages).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Header, Metadata, Schema

from bus.errors import ConfigError

MAGIC = b"\x89MCAP0\r\n"
_RECORD = struct.Struct("<BQ")          # opcode, length
_MESSAGE = struct.Struct("<HIQQ")       # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")   # start, end, uncompressed size, crc, compression name length

ProgressFn = Callable[[int, int], None]  # (bytes read, file size)


class RawMessage(NamedTuple):
    """A message record as stored: times in ns on the writer's clock, the payload undecoded."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: memoryview


Record = Header | Schema | Channel | Metadata | Attachment | RawMessage


@dataclass(slots=True)
class ScanEnd:
    """How a scan ended. `complete`: the data section ended with its DataEnd record."""

    complete: bool = False
    stop_reason: str = ""      # why reading stopped early ('' when complete)
    bytes_read: int = 0        # end of the last top-level record read whole
    total_bytes: int = 0


def _read(data: bytes, record_type: type) -> Record:
    return record_type.read(ReadDataStream(BytesIO(data)))


def _decompress(compression: str, data: bytes, size: int) -> tuple[bytes, bool]:
    """The chunk's records and whether they are all there (a cut chunk gives its whole zstd blocks)."""
    if compression == "":
        return data, len(data) == size
    if compression != "zstd":
        raise ConfigError(f"chunk compression: expected zstd or none (what locokit writes), got {compression!r}")
    try:
        return zstandard.decompress(data, max_output_size=size), True
    except zstandard.ZstdError:
        return zstandard.ZstdDecompressor().decompressobj().decompress(data), False


def _chunk_records(body: bytes) -> tuple[list[Record], bool]:
    """The records of one chunk record's body; False when the chunk was cut."""
    if len(body) < _CHUNK_HEAD.size:
        return [], False
    _, _, size, _, name_len = _CHUNK_HEAD.unpack_from(body)
    at = _CHUNK_HEAD.size
    compression = body[at:at + name_len].decode()
    at += name_len
    if len(body) < at + 8:
        return [], False
    (data_len,) = struct.unpack_from("<Q", body, at)
    data = body[at + 8:at + 8 + data_len]
    buf, whole = _decompress(compression, data, size)
    whole = whole and len(data) == data_len
    out: list[Record] = []
    view, at, end = memoryview(buf), 0, len(buf)
    while at + _RECORD.size <= end:
        opcode, length = _RECORD.unpack_from(buf, at)
        start, stop = at + _RECORD.size, at + _RECORD.size + length
        if stop > end:  # a record cut by the end of what could be decompressed
            return out, False
        if opcode == Opcode.MESSAGE:
            out.append(RawMessage(*_MESSAGE.unpack_from(buf, start), view[start + _MESSAGE.size:stop]))
        elif opcode == Opcode.SCHEMA:
            out.append(_read(buf[start:stop], Schema))
        elif opcode == Opcode.CHANNEL:
            out.append(_read(buf[start:stop], Channel))
        at = stop
    return out, whole and at == end


_TOP_LEVEL: dict[int, type] = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
                               Opcode.METADATA: Metadata, Opcode.ATTACHMENT: Attachment}


class McapScan:
    """Iterate `records()` once; then `end` says whether the file was whole and where it stopped.

    Raises ConfigError naming the file when it is missing or not MCAP at all; a file that is MCAP
    but cut short is not an error: `end.complete` is False and `end.stop_reason` says why.
    """

    def __init__(self, path: Path | str, *, progress: ProgressFn | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            what = "a directory" if self.path.is_dir() else "no such file"
            raise ConfigError(f"{self.path}: expected an MCAP log (e.g. from `locokit run --log`), got {what}")
        self.end = ScanEnd(total_bytes=self.path.stat().st_size)
        self._progress = progress
        with self.path.open("rb") as fh:
            magic = fh.read(len(MAGIC))
        if magic != MAGIC:
            got = f"{magic.hex(' ')} ({magic!r})" if magic else "an empty file"
            raise ConfigError(f"{self.path}: not an MCAP file: expected the magic bytes {MAGIC.hex(' ')}, got {got}")

    def records(self) -> Iterator[Record]:
        end = self.end
        with self.path.open("rb") as fh:
            fh.seek(len(MAGIC))
            end.bytes_read = len(MAGIC)
            while True:
                head = fh.read(_RECORD.size)
                if len(head) < _RECORD.size:
                    end.stop_reason = (f"the file ends at byte {end.bytes_read} without a DataEnd record "
                                       "(the writer did not finish)")
                    return
                opcode, length = _RECORD.unpack(head)
                body = fh.read(length)
                cut = len(body) < length
                if opcode == Opcode.DATA_END and not cut:
                    end.complete, end.bytes_read = True, end.bytes_read + _RECORD.size + length
                    return
                if opcode == Opcode.CHUNK:
                    records, whole = _chunk_records(body)
                    yield from records
                    cut = cut or not whole
                elif opcode in _TOP_LEVEL and not cut:
                    yield _read(body, _TOP_LEVEL[opcode])
                elif opcode == Opcode.MESSAGE and not cut:
                    yield RawMessage(*_MESSAGE.unpack_from(body), memoryview(body)[_MESSAGE.size:])
                if cut:
                    end.stop_reason = (f"cut inside a {_opcode_name(opcode)} record at byte {end.bytes_read} "
                                       f"({len(body)} of its {length} bytes are in the file)")
                    return
                end.bytes_read += _RECORD.size + length
                if self._progress is not None:
                    self._progress(end.bytes_read, end.total_bytes)


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode:#x})"
