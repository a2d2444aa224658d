"""An emulated MIP IMU: writes MIP packets of a given motion at a fixed rate into a serial port.

For tests and bench set-ups without the device: `SerialImu` reads it through a real pyserial
port, a pseudo-terminal pair (`PtyPair`: the emulator writes the master side, `SerialImu` opens
the slave's /dev/pts path) or any port pyserial can open. The motion is given in locokit's frames
(base in world quaternion, base-frame gyro rad/s and accel m/s²) and turned into the device's
frames by the same `MipFrames` mounting that `SerialImu` applies, so what goes in comes back out.

    python -m hw_bridge.imu_emulated --pty --rate-hz 200 --motion rocking
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence

import numpy as np

from bus import quaternion
from hw_bridge.imu_common import STANDARD_GRAVITY
from hw_bridge.imu_mip import MipFrames, encode_filter_quaternion, encode_imu_packet

Motion = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]   # t -> (quat, gyro, accel)


def still(roll_rad: float = 0.0, pitch_rad: float = 0.0) -> Motion:
    """A base at rest, tilted by roll then pitch: gravity's reaction (+g up) seen in the base frame."""
    cr, sr, cp, sp = math.cos(roll_rad / 2), math.sin(roll_rad / 2), math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    quat = np.array([cp * cr, cp * sr, sp * cr, -sp * sr])   # q = q_pitch(y) ⊗ q_roll(x)
    accel = quaternion.to_matrix(quat).T @ np.array([0.0, 0.0, STANDARD_GRAVITY])
    return lambda t: (quat, np.zeros(3), accel)


def rocking(amplitude_rad: float = 0.1, period_s: float = 2.0) -> Motion:
    """Roll about the base's x axis, φ = A sin(2π t / T), with matching gyro and (quasi-static) accel."""
    omega = 2 * math.pi / period_s

    def motion(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        phi = amplitude_rad * math.sin(omega * t)
        rate = amplitude_rad * omega * math.cos(omega * t)
        quat = np.array([math.cos(phi / 2), math.sin(phi / 2), 0.0, 0.0])
        accel = np.array([0.0, STANDARD_GRAVITY * math.sin(phi), STANDARD_GRAVITY * math.cos(phi)])
        return quat, np.array([rate, 0.0, 0.0]), accel

    return motion


MOTIONS: dict[str, Callable[[], Motion]] = {"still": still, "rocking": rocking}


class PtyPair:
    """A pseudo-terminal: write bytes into `write`, open `path` with pyserial on the other side.

    The master is non-blocking: with nobody reading, bytes beyond the kernel's buffer are dropped
    and counted (`overruns`), as a device's UART would lose them, instead of stalling the writer.
    """

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)   # no line discipline: 0x0D stays 0x0D before pyserial configures the port
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.overruns = 0

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                raise
            self.overruns += 1

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):  # already closed
                os.close(fd)
        self.master = self._slave = -1

    def __enter__(self) -> PtyPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class EmulatedMipImu:
    """Streams `motion` as MIP packets at `rate_hz` to `write` from a thread, on absolute deadlines.

    layout "sensor": one 0x80 packet per sample (scaled accel, scaled gyro, 0x0A quaternion);
    "sensor+filter": a 0x80 packet (accel, gyro) and a 0x82 packet (attitude quaternion) per sample.
    """

    def __init__(self, write: Callable[[bytes], object], motion: Motion, *, rate_hz: float = 200.0,
                 frames: MipFrames | None = None, layout: str = "sensor",
                 clock: Callable[[], float] = time.monotonic) -> None:
        if layout not in ("sensor", "sensor+filter"):
            raise ValueError(f"layout: expected 'sensor' or 'sensor+filter', got {layout!r}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
        self._write = write
        self.motion = motion
        self.rate_hz = rate_hz
        self.frames = frames or MipFrames()
        self.layout = layout
        self._clock = clock
        self.samples = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def packets_at(self, t: float) -> bytes:
        """The bytes the device sends for its sample at `t` (pure)."""
        quat_ned, gyro_s, accel_g = self.frames.to_mip(*self.motion(t))
        if self.layout == "sensor":
            return encode_imu_packet(accel_g, gyro_s, quat_ned)
        return encode_imu_packet(accel_g, gyro_s) + encode_filter_quaternion(quat_ned)

    def start(self) -> EmulatedMipImu:
        self._thread = threading.Thread(target=self._run, name="imu-mip-emulator", daemon=True)
        self._thread.start()
        return self

    def run(self, duration_s: float = math.inf) -> None:
        """Stream in this thread for `duration_s` (or until `close()`)."""
        period = 1.0 / self.rate_hz
        t0 = self._clock()
        deadline = t0
        while not self._stop.is_set() and deadline - t0 < duration_s:
            self._write(self.packets_at(deadline - t0))
            self.samples += 1
            deadline += period
            late = self._clock() - deadline
            if late > period:             # skip ahead rather than burst (a device does not catch up)
                deadline += period * math.floor(late / period)
            self._stop.wait(max(0.0, deadline - self._clock()))

    def _run(self) -> None:
        self.run()

    def close(self) -> None:
        """Stop streaming; safe to call twice."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def __enter__(self) -> EmulatedMipImu:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _bounded(text: str, low: float, high: float, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not low < value <= high:   # NaN fails too
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def _rate_hz(text: str) -> float:
    # a MIP device streams at most a few kHz; far above that the writes, not the rate, would set the pace
    return _bounded(text, 0.0, 10_000.0, "a rate > 0 and <= 10000 Hz")


def _duration_s(text: str) -> float:
    return _bounded(text, 0.0, 1e9, "seconds > 0 and <= 1e9")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hw_bridge.imu_emulated",
                                     description="Stream an emulated MicroStrain MIP IMU into a serial port.")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="create a pseudo-terminal and print its path")
    where.add_argument("--port", help="a serial device or pyserial URL to write to")
    parser.add_argument("--baud", type=int, default=115200)
    parser.add_argument("--rate-hz", type=_rate_hz, default=200.0, help="samples per second, up to 10000 "
                        "(default 200)")
    parser.add_argument("--motion", choices=sorted(MOTIONS), default="still")
    parser.add_argument("--layout", choices=("sensor", "sensor+filter"), default="sensor")
    parser.add_argument("--duration-s", type=_duration_s, default=math.inf,
                        help="stop after this many seconds (default: never)")
    args = parser.parse_args(argv)
    if args.pty:
        port = PtyPair()
        write, close = port.write, port.close
        print(f"emulated MIP IMU on {port.path} ({args.rate_hz:g} Hz, {args.motion}); Ctrl-C stops", flush=True)
    else:
        import serial

        try:
            dev = serial.serial_for_url(args.port, baudrate=args.baud)
        except (serial.SerialException, ValueError) as exc:   # no such device, busy, a bad URL or baud rate
            print(f"python -m hw_bridge.imu_emulated: cannot open --port {args.port}: {exc}", file=sys.stderr)
            return 2
        write, close = dev.write, dev.close
    emulator = EmulatedMipImu(write, MOTIONS[args.motion](), rate_hz=args.rate_hz, layout=args.layout)
    try:
        emulator.run(args.duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        close()
    print(f"{emulator.samples} samples written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
