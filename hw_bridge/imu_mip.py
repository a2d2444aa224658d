"""A MicroStrain MIP IMU (3DM-GX5, 3DM-CV7 class) on a serial port: parser, encoder, frames, `SerialImu`.

A MIP packet (the MIP Data Communications Protocol, DCP; field layouts as in MicroStrain's public
mip_sdk) is, all multi-byte values big-endian:

    0x75 0x65 | descriptor set (1) | payload length (1) | fields ... | Fletcher-16 checksum (2)

and each field is `length (1, including these two bytes) | descriptor (1) | data`. The checksum
runs over every byte before it, sync bytes included: a = Σ byte, b = Σ a (both mod 256), sent
a then b. What this module reads:

| set  | field | what                                             | data                                  |
| ---- | ----- | ------------------------------------------------ | ------------------------------------- |
| 0x80 | 0x04  | scaled accelerometer, sensor frame, g             | 3 × float32                           |
| 0x80 | 0x05  | scaled gyro, sensor frame, rad/s                  | 3 × float32                           |
| 0x80 | 0x0A  | complementary-filter quaternion, sensor in NED    | 4 × float32 (w, x, y, z)              |
| 0x82 | 0x03  | estimation-filter attitude quaternion, in NED     | 4 × float32 (w, x, y, z), u16 valid   |

Other fields (timestamps, magnetometer, ...) are skipped. The quaternion q maps sensor-frame
vectors into NED (p_ned = q p_sensor q*). MIP sensors are x forward, y right, z down at rest
(accel (0, 0, -1) g when level); locokit's base frame is x forward, y left, z up and its world
z up. `MipFrames` converts, with the configured mounting rotation `base_from_sensor`
(v_base = R v_sensor) and the world taken as NED turned half a turn about north (x north, y west,
z up). docs/imu.md.
"""

from __future__ import annotations

import logging
import math
import operator
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bus import quaternion
from bus.errors import BridgeError
from hw_bridge.imu_common import STANDARD_GRAVITY, ImuStats, LatestImu, NewestReading, Reading

log = logging.getLogger("locokit.hw_bridge.imu")

SYNC1, SYNC2 = 0x75, 0x65
HEADER_LENGTH = 4
CHECKSUM_LENGTH = 2
MAX_PACKET_LENGTH = HEADER_LENGTH + 255 + CHECKSUM_LENGTH

SENSOR_DATA_SET = 0x80
SCALED_ACCEL = 0x04
SCALED_GYRO = 0x05
COMP_QUATERNION = 0x0A
FILTER_DATA_SET = 0x82
ATT_QUATERNION = 0x03

# The mounting of a sensor whose axes lie along the base's (x forward) with its z down, as a MIP
# device sits right way up: y and z flip. Also MIP's NED world into locokit's z-up world.
FLIP_YZ = np.diag([1.0, -1.0, -1.0])
ROTATION_TOLERANCE = 1e-6
QUAT_NORM_TOLERANCE = 0.01   # a float32 quaternion further from unit length than this is not a rotation


class MipFieldError(ValueError):
    """A packet passed its checksum but its fields do not fit the MIP layout."""


def fletcher16(data: bytes) -> int:
    """MIP's checksum of `data` (everything before the checksum): (a << 8) | b."""
    n = len(data)
    a = sum(data) & 0xFF
    b = sum(map(operator.mul, data, range(n, 0, -1))) & 0xFF  # Σ_i a_i = Σ_k (n - k) data[k]
    return (a << 8) | b


def encode_packet(descriptor_set: int, fields: list[tuple[int, bytes]]) -> bytes:
    """A whole MIP packet: header, the `(field descriptor, data)` fields in order, checksum."""
    payload = b"".join(bytes((len(data) + 2, desc)) + data for desc, data in fields)
    if len(payload) > 255:
        raise ValueError(f"MIP payload: expected at most 255 bytes, got {len(payload)}")
    body = bytes((SYNC1, SYNC2, descriptor_set, len(payload))) + payload
    return body + fletcher16(body).to_bytes(2, "big")


def _vec(values: np.ndarray, n: int) -> bytes:
    return struct.pack(f">{n}f", *np.asarray(values, dtype=np.float64).reshape(n))


def encode_imu_packet(accel_g: np.ndarray, gyro: np.ndarray, quat: np.ndarray | None = None) -> bytes:
    """A 0x80 packet: scaled accel (g), scaled gyro (rad/s), and the 0x0A quaternion when given (MIP frames)."""
    fields = [(SCALED_ACCEL, _vec(accel_g, 3)), (SCALED_GYRO, _vec(gyro, 3))]
    if quat is not None:
        fields.append((COMP_QUATERNION, _vec(quat, 4)))
    return encode_packet(SENSOR_DATA_SET, fields)


def encode_filter_quaternion(quat: np.ndarray, valid: bool = True) -> bytes:
    """A 0x82 packet with the estimation filter's attitude quaternion (MIP frames)."""
    return encode_packet(FILTER_DATA_SET, [(ATT_QUATERNION, _vec(quat, 4) + struct.pack(">H", int(valid)))])


@dataclass(frozen=True, slots=True)
class MipPacket:
    descriptor_set: int
    fields: tuple[tuple[int, bytes], ...]   # (field descriptor, data without the field header)


def split_fields(packet: bytes) -> tuple[tuple[int, bytes], ...]:
    """The fields of a checksum-valid packet; MipFieldError if their lengths do not tile the payload."""
    payload = packet[HEADER_LENGTH:-CHECKSUM_LENGTH]
    fields, k = [], 0
    while k < len(payload):
        length = payload[k]
        if length < 2 or k + length > len(payload):
            raise MipFieldError(f"field at payload byte {k}: length {length} does not fit {len(payload)} bytes")
        fields.append((payload[k + 1], bytes(payload[k + 2:k + length])))
        k += length
    return tuple(fields)


class MipParser:
    """Bytes in, packets out. Resynchronises on the sync bytes after garbage, keeps a partial packet
    for the next `feed`, counts and drops checksum failures (and rescans inside them, as a real packet
    may start within a corrupt one) and packets whose fields do not fit."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.packets = 0
        self.checksum_errors = 0
        self.malformed = 0
        self.discarded_bytes = 0
        self.last_error = ""

    def feed(self, data: bytes) -> list[MipPacket]:
        buf = self._buf
        buf += data
        out: list[MipPacket] = []
        i = 0
        while True:
            j = buf.find(b"\x75\x65", i)
            if j < 0:
                keep = 1 if buf and buf[-1] == SYNC1 else 0   # the first sync byte may have come alone
                end = max(i, len(buf) - keep)
                self.discarded_bytes += end - i
                i = end
                break
            self.discarded_bytes += j - i
            i = j
            if len(buf) - j < HEADER_LENGTH:
                break
            total = HEADER_LENGTH + buf[j + 3] + CHECKSUM_LENGTH
            if len(buf) - j < total:
                break
            packet = bytes(buf[j:j + total])
            want = int.from_bytes(packet[-2:], "big")
            got = fletcher16(packet[:-2])
            if got != want:
                self.checksum_errors += 1
                self.last_error = f"checksum 0x{got:04x}, packet says 0x{want:04x} (set 0x{packet[2]:02x})"
                self.discarded_bytes += 1
                i = j + 1   # rescan from the next byte
                continue
            i = j + total
            try:
                if packet[2] == 0:
                    raise MipFieldError("descriptor set 0x00")
                out.append(MipPacket(packet[2], split_fields(packet)))
                self.packets += 1
            except MipFieldError as exc:
                self.malformed += 1
                self.last_error = str(exc)
        del buf[:i]
        return out


@dataclass(frozen=True, slots=True)
class MipImuData:
    """The IMU fields of one packet, in MIP's frames and units (None: not in this packet)."""

    accel_g: np.ndarray | None = None
    gyro: np.ndarray | None = None
    quat: np.ndarray | None = None      # sensor in NED, (w, x, y, z)
    quat_invalid: bool = False          # a 0x82 quaternion the device flags invalid (filter not running)


def _floats(data: bytes, n: int, extra: int, what: str) -> tuple[float, ...]:
    if len(data) != 4 * n + extra:
        raise MipFieldError(f"{what}: expected {4 * n + extra} data bytes, got {len(data)}")
    return struct.unpack_from(f">{n}f", data)


def decode_imu(packet: MipPacket) -> MipImuData:
    """The fields this module reads; MipFieldError when one has the wrong length."""
    accel = gyro = quat = None
    invalid = False
    for desc, data in packet.fields:
        if packet.descriptor_set == SENSOR_DATA_SET:
            if desc == SCALED_ACCEL:
                accel = np.array(_floats(data, 3, 0, "scaled accel (0x80, 0x04)"))
            elif desc == SCALED_GYRO:
                gyro = np.array(_floats(data, 3, 0, "scaled gyro (0x80, 0x05)"))
            elif desc == COMP_QUATERNION:
                quat = np.array(_floats(data, 4, 0, "quaternion (0x80, 0x0A)"))
        elif packet.descriptor_set == FILTER_DATA_SET and desc == ATT_QUATERNION:
            q = np.array(_floats(data, 4, 2, "attitude quaternion (0x82, 0x03)"))
            if struct.unpack_from(">H", data, 16)[0] == 0:
                invalid = True
            else:
                quat = q
    return MipImuData(accel, gyro, quat, invalid)


def check_rotation(r: np.ndarray, where: str) -> np.ndarray:
    """`r` as a float 3×3 proper rotation (orthonormal, det +1), or ValueError naming `where`."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"{where}: expected a finite 3x3 matrix, got {r.tolist()}")
    if not (np.allclose(r @ r.T, np.eye(3), atol=ROTATION_TOLERANCE) and abs(np.linalg.det(r) - 1) < 1e-6):
        raise ValueError(f"{where}: expected a rotation (orthonormal rows, determinant +1), got {r.tolist()}")
    return r


class MipFrames:
    """MIP's frames and units to locokit's, and back (the emulated device uses `to_mip`).

    base_from_sensor: R with v_base = R v_sensor. The default, diag(1, -1, -1), is a MIP device
    mounted right way up with its x arrow pointing forward.
    """

    def __init__(self, base_from_sensor: np.ndarray = FLIP_YZ) -> None:
        self.r_bs = check_rotation(base_from_sensor, "base_from_sensor")
        self._q_bs = quaternion.from_matrix(self.r_bs)
        self._q_sb = quaternion.conjugate(self._q_bs)
        self._q_wn = quaternion.from_matrix(FLIP_YZ)   # NED -> world (x north, y west, z up)
        self._q_nw = quaternion.conjugate(self._q_wn)

    def to_project(self, quat_ned: np.ndarray, gyro: np.ndarray, accel_g: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base in world quaternion, base-frame gyro rad/s, base-frame accel m/s²)."""
        q = quaternion.multiply(quaternion.multiply(self._q_wn, quat_ned), self._q_sb)
        norm = math.sqrt(float(q @ q))
        if norm > 0:
            q = q / norm
        return q, self.r_bs @ gyro, self.r_bs @ (accel_g * STANDARD_GRAVITY)

    def to_mip(self, quat: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The inverse: (sensor in NED quaternion, sensor-frame gyro rad/s, sensor-frame accel g)."""
        q = quaternion.multiply(quaternion.multiply(self._q_nw, quat), self._q_bs)
        return q, self.r_bs.T @ gyro, self.r_bs.T @ accel / STANDARD_GRAVITY


class MipAssembler:
    """Packets into readings: a reading needs accel and gyro of one 0x80 packet and the newest
    quaternion (0x80/0x0A or 0x82/0x03). Its time is the older of the two arrivals, so a quaternion
    that stops coming makes the reading go stale with it."""

    def __init__(self, frames: MipFrames) -> None:
        self.frames = frames
        self._quat: np.ndarray | None = None
        self._t_quat = -math.inf
        self.malformed = 0
        self.nonfinite = 0
        self.quat_invalid = 0
        self.last_error = ""

    def packet(self, packet: MipPacket, t: float) -> Reading | None:
        try:
            data = decode_imu(packet)
        except MipFieldError as exc:
            self.malformed += 1
            self.last_error = str(exc)
            return None
        if data.quat_invalid:
            self.quat_invalid += 1
            self.last_error = ("attitude quaternion (0x82, 0x03) flagged invalid by the device (its estimation "
                               "filter is not running): ignored, so the samples go stale")
        if data.quat is not None:
            norm = float(np.linalg.norm(data.quat))
            if math.isfinite(norm) and abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
                self.malformed += 1
                self.last_error = f"quaternion of norm {norm:.4f} is not a rotation"
            else:
                self._quat, self._t_quat = data.quat, t
        if data.accel_g is None or data.gyro is None or self._quat is None:
            return None
        quat, gyro, accel = self.frames.to_project(self._quat, data.gyro, data.accel_g)
        if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            self.nonfinite += 1   # passed on: the watchdog's non-finite rule acts on it
        return (min(t, self._t_quat), quat, gyro, accel)


def _default_open(port: str, baud: int, timeout_s: float):
    import serial  # pyserial: imported when a serial IMU is configured

    return serial.serial_for_url(port, baudrate=baud, timeout=timeout_s)


class SerialImu(NewestReading):
    """`ImuSource` for a MIP IMU on a serial port (a device path, or any pyserial URL such as `loop://`).

    A background thread reads the port, parses and converts; `latest()` is the newest reading. The
    device is expected to stream already (set its message format with MicroStrain's tools: 0x80
    accel + gyro + quaternion, or 0x80 accel + gyro and 0x82 attitude). A port that fails is reopened
    every `reopen_s`; counters say what was dropped (`stats()`).
    """

    def __init__(self, port: str, baud: int = 115200, *, frames: MipFrames | None = None,
                 stale_timeout_s: float = 0.05, clock: Callable[[], float] = time.monotonic,
                 read_timeout_s: float = 0.02, reopen_s: float = 0.5,
                 open_port: Callable[[str, int, float], object] = _default_open) -> None:
        self.port = port
        self.baud = baud
        self._latest = LatestImu(stale_timeout_s, clock)
        self._clock = clock
        self._parser = MipParser()
        self._assembler = MipAssembler(frames or MipFrames())
        self._open_port = open_port
        self._read_timeout_s = read_timeout_s
        self._reopen_s = reopen_s
        self.io_errors = 0
        self._last_error = ""   # the newest refusal, whoever refused: the port, the parser or the assembler
        self._received = 0
        # Called with each new reading on the reader thread (locokit imu-driver publishes from it).
        self.listener: Callable[[Reading], None] | None = None
        self._stop = threading.Event()
        try:
            self._serial = open_port(port, baud, read_timeout_s)
        except Exception as exc:  # pyserial raises SerialException, ValueError, OSError
            raise BridgeError(f"IMU serial port {port!r} at {baud} baud: cannot open ({exc})") from None
        self._thread = threading.Thread(target=self._run, name=f"imu-mip {port}", daemon=True)
        self._thread.start()

    @classmethod
    def from_config(cls, cfg, transport: object, robot_id: str, clock: Callable[[], float]) -> SerialImu:
        """From an ImuConfig (hw_bridge/imu_config.py); the transport is not used."""
        return cls(cfg.port, cfg.baud, frames=MipFrames(cfg.base_from_sensor), stale_timeout_s=cfg.stale_timeout_s,
                   clock=clock)

    def stats(self) -> ImuStats:
        p, a = self._parser, self._assembler
        age = self._latest.age_s()
        return ImuStats(source=f"mip:{self.port}", received=self._received, malformed=p.malformed + a.malformed,
                        checksum_errors=p.checksum_errors, discarded_bytes=p.discarded_bytes, lost=0,
                        nonfinite=a.nonfinite, quat_invalid=a.quat_invalid, io_errors=self.io_errors, age_s=age,
                        stale=age > self._latest.stale_timeout_s, last_error=self._last_error)

    def feed(self, data: bytes, t: float) -> None:
        """Parse bytes that arrived at `t` (the reader thread's step; also for tests without a port)."""
        p, a = self._parser, self._assembler
        refused = p.checksum_errors + p.malformed
        packets = p.feed(data)
        if p.checksum_errors + p.malformed > refused:
            self._last_error = p.last_error
        for packet in packets:
            refused = a.malformed + a.quat_invalid
            reading = a.packet(packet, t)
            if a.malformed + a.quat_invalid > refused:
                self._last_error = a.last_error
            if reading is not None:
                self._latest.put(reading)
                self._received += 1
                if self.listener is not None:
                    try:
                        self.listener(reading)
                    except Exception:  # the reader thread must go on
                        log.exception("IMU listener on %s failed", self.port)

    def _run(self) -> None:
        port = self._serial
        while not self._stop.is_set():
            try:
                if port is None:
                    port = self._open_port(self.port, self.baud, self._read_timeout_s)
                    self._serial = port
                    log.warning("IMU serial port %s reopened", self.port)
                data = port.read(max(1, port.in_waiting))
            except Exception as exc:  # a pulled cable, a closed pty: count, close, retry
                if self._stop.is_set():
                    break
                self.io_errors += 1
                self._last_error = f"{type(exc).__name__}: {exc}"
                if self.io_errors <= 10 or self.io_errors % 100 == 0:
                    log.warning("IMU serial port %s failed (#%d): %s", self.port, self.io_errors, exc)
                _close_quietly(port)
                port = self._serial = None
                self._stop.wait(self._reopen_s)
                continue
            if data:
                self.feed(data, self._clock())

    def close(self) -> None:
        """Stop the reader and close the port; safe to call twice."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0 + self._read_timeout_s)
        _close_quietly(self._serial)
        self._serial = None

    def __enter__(self) -> SerialImu:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _close_quietly(port: object) -> None:
    if port is not None:
        try:
            port.close()
        except Exception:  # closing a port that already failed
            log.debug("closing the IMU port failed", exc_info=True)
