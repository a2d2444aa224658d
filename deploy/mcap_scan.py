"""Reads an MCAP file's records forwards, up to the cut when the writer was killed mid-file.

A killed writer leaves no summary, no footer and usually a half-written chunk. `make_reader`
needs the footer, and mcap's `StreamReader` drops the half-written chunk whole; here the
top-level records are framed by hand (opcode, length) so that a short last chunk still gives
the complete records its zstd blocks hold. Records inside a chunk are framed the same way
rather than through `breakup_chunk`, which builds an object per message and takes about
twice as long on a 10-minute log (150 000 messages).

A damaged file (flipped bytes, a disk error) is read as far as it can be framed: a chunk whose
checksum does not match, that does not decompress, or whose records do not parse is skipped
whole and named in `ScanEnd.skipped` (its messages could be any of them), as is a top-level
record that does not parse; reading goes on with the next record. A record whose length runs
past the end of the file ends the scan, as a cut does: nothing after it can be framed.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import NamedTuple

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.writer import MCAP0_MAGIC

from bus.errors import ConfigError

MAGIC = MCAP0_MAGIC   # how an MCAP file begins and ends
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
    skipped: list[str] = field(default_factory=list)   # damaged records left out, each with where and why


class _DamagedRecordError(Exception):
    """A record that is in the file whole but cannot be read: skipped, with this as the reason."""


# What a damaged record's bytes raise while they are taken apart (struct, UTF-8, mcap's readers, zstd, a size
# field read as a huge allocation).
_BAD_BYTES = (struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError, EOFError, KeyError,
              IndexError, zstandard.ZstdError)


def _read(data: bytes, record_type: type) -> Record:
    return record_type.read(ReadDataStream(BytesIO(data)))


def _decompress(compression: str, data: bytes, size: int, cut: bool) -> tuple[bytes, bool]:
    """The chunk's records and whether they are all there (a cut chunk gives its whole zstd blocks)."""
    if compression == "":
        return data, len(data) == size
    if compression != "zstd":
        raise _DamagedRecordError(f"its compression {compression!r} is not zstd or none (what locokit writes)")
    try:
        return zstandard.decompress(data, max_output_size=size), True
    except zstandard.ZstdError as exc:
        if not cut:   # all its bytes are there, so they are damaged
            raise _DamagedRecordError(f"it does not decompress ({exc})") from None
        return zstandard.ZstdDecompressor().decompressobj().decompress(data), False


def _chunk_records(body: bytes, cut: bool) -> tuple[list[Record], bool]:
    """The records of one chunk record's body; False when the chunk was cut. Raises _DamagedRecordError for a
    whole chunk that cannot be read."""
    if len(body) < _CHUNK_HEAD.size:
        return [], False
    _, _, size, crc, name_len = _CHUNK_HEAD.unpack_from(body)
    at = _CHUNK_HEAD.size
    if len(body) < at + name_len + 8:
        if cut:
            return [], False
        raise _DamagedRecordError(f"its compression name's length {name_len} runs past the chunk")
    compression = body[at:at + name_len].decode()
    at += name_len
    (data_len,) = struct.unpack_from("<Q", body, at)
    data = body[at + 8:at + 8 + data_len]
    if not cut and len(data) != data_len:
        raise _DamagedRecordError(f"its data length {data_len} does not fit the chunk")
    buf, whole = _decompress(compression, data, size, cut)
    whole = whole and len(data) == data_len
    if whole and crc and zlib.crc32(buf) != crc:   # 0: the writer computed none
        raise _DamagedRecordError(f"its CRC-32 is {zlib.crc32(buf):#010x}, the chunk says {crc:#010x}")
    out: list[Record] = []
    view, at, end = memoryview(buf), 0, len(buf)
    while at + _RECORD.size <= end:
        opcode, length = _RECORD.unpack_from(buf, at)
        start, stop = at + _RECORD.size, at + _RECORD.size + length
        if stop > end:  # a record cut by the end of what could be decompressed
            if whole:
                raise _DamagedRecordError(f"a record at offset {at} inside it claims {length} bytes, past the "
                                          "chunk's end")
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
                # never more than the file holds: a damaged length field must not become a huge allocation
                body = fh.read(min(length, end.total_bytes - end.bytes_read - _RECORD.size))
                cut = len(body) < length
                if opcode == Opcode.DATA_END and not cut:
                    end.complete, end.bytes_read = True, end.bytes_read + _RECORD.size + length
                    return
                try:
                    if opcode == Opcode.CHUNK:
                        records, whole = _chunk_records(body, cut)
                        yield from records
                        cut = cut or not whole
                    elif opcode in _TOP_LEVEL and not cut:
                        yield _read(body, _TOP_LEVEL[opcode])
                    elif opcode == Opcode.MESSAGE and not cut:
                        yield RawMessage(*_MESSAGE.unpack_from(body), memoryview(body)[_MESSAGE.size:])
                except (_DamagedRecordError, *_BAD_BYTES) as exc:
                    why = str(exc) if isinstance(exc, _DamagedRecordError) else f"{type(exc).__name__}: {exc}"
                    if cut:
                        end.stop_reason = (f"a damaged {_opcode_name(opcode)} record at byte {end.bytes_read} "
                                           f"runs past the end of the file ({why})")
                        return
                    end.skipped.append(f"{_opcode_name(opcode)} record at byte {end.bytes_read} ({length} bytes): "
                                       f"{why}")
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
