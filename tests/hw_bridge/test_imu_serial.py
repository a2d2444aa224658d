"""SerialImu end to end: the emulated MIP device writes, SerialImu reads through a real pyserial port
(a pseudo-terminal pair, and pyserial's loop://), parses and converts (hw_bridge/imu_mip.py, imu_emulated.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import serial

from bus.errors import BridgeError
from hw_bridge.imu_emulated import EmulatedMipImu, PtyPair, main, rocking, still
from hw_bridge.imu_mip import MipFrames, SerialImu, encode_filter_quaternion, encode_imu_packet
from tests.waiting import wait_for

FLOAT32 = 1e-6   # MIP sends float32


def assert_reading_matches(reading, want) -> None:
    _, quat, gyro, accel = reading
    q_want, g_want, a_want = want
    assert abs(abs(float(np.dot(quat, q_want))) - 1.0) < FLOAT32
    np.testing.assert_allclose(gyro, g_want, atol=FLOAT32)
    np.testing.assert_allclose(accel, a_want, atol=10 * FLOAT32)


@pytest.mark.parametrize("layout", ["sensor", "sensor+filter"])
def test_serial_imu_reads_the_emulated_device_through_a_pty(layout):
    # A mounting other than the default, so the frames are exercised both ways.
    frames = MipFrames(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
    motion = still(roll_rad=0.1, pitch_rad=-0.2)
    with PtyPair() as pty, SerialImu(pty.path, 921600, frames=frames, stale_timeout_s=0.05) as imu:
        assert imu.latest() is None and imu.is_stale()
        with EmulatedMipImu(pty.write, motion, rate_hz=500, frames=frames, layout=layout).start() as device:
            wait_for(lambda: imu.stats().received >= 50, "50 samples")
            t_before = time.monotonic()
            reading = imu.latest()
            assert_reading_matches(reading, motion(0.0))
            assert reading[0] <= t_before and not imu.is_stale()
            stats = imu.stats()
            assert (stats.malformed, stats.checksum_errors, stats.io_errors) == (0, 0, 0)
            assert stats.source == f"mip:{pty.path}" and device.samples >= 50
        # The device stops: the newest reading stays, and goes stale after the timeout.
        wait_for(imu.is_stale, "the reading to go stale", timeout_s=1.0)
        assert imu.latest() is not None and imu.stats().stale


def test_serial_imu_follows_motion_and_counts_line_noise():
    motion = rocking(amplitude_rad=0.2, period_s=0.5)
    device = EmulatedMipImu(lambda b: None, motion)
    with PtyPair() as pty, SerialImu(pty.path) as imu:
        for k in range(20):
            t = k * 0.005
            pty.write(b"\x75noise\x00" + device.packets_at(t))
            wait_for(lambda k=k: imu.stats().received == k + 1, f"sample {k}")
            assert_reading_matches(imu.latest(), motion(t))
        bad = bytearray(device.packets_at(0.0))
        bad[8] ^= 0xFF
        pty.write(bytes(bad) + device.packets_at(0.1))
        wait_for(lambda: imu.stats().received == 21, "the packet after the corrupt one")
        stats = imu.stats()
        assert stats.checksum_errors == 1 and stats.discarded_bytes >= 20 * len(b"\x75noise\x00")
        assert "checksum" in stats.last_error


def test_serial_imu_on_pyserial_loop_url():
    port = serial.serial_for_url("loop://", timeout=0.01)
    level = encode_imu_packet(np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 0.5]), np.array([1.0, 0, 0, 0]))
    with SerialImu("loop://", open_port=lambda *_: port) as imu:
        port.write(level)
        wait_for(lambda: imu.latest() is not None, "the looped-back packet")
        _, _, gyro, accel = imu.latest()
        np.testing.assert_allclose(gyro, [0.0, 0.0, -0.5])       # about NED down = minus about z up
        np.testing.assert_allclose(accel, [0.0, 0.0, 9.80665])


class SilentPort:
    """A port that never has bytes: the test feeds SerialImu directly."""

    in_waiting = 0

    def read(self, n: int) -> bytes:
        time.sleep(0.01)
        return b""

    def close(self) -> None:
        pass


def test_a_quaternion_the_device_flags_invalid_shows_in_stats_and_is_the_newest_error():
    level = np.array([1.0, 0.0, 0.0, 0.0])
    accel_gyro = encode_imu_packet(np.array([0.0, 0.0, -1.0]), np.zeros(3))
    corrupt = bytearray(accel_gyro)
    corrupt[-1] ^= 0xFF
    with SerialImu("fake", open_port=lambda *_: SilentPort()) as imu:
        imu.feed(encode_filter_quaternion(level) + accel_gyro, 1.0)
        imu.feed(bytes(corrupt), 1.01)
        assert "checksum" in imu.stats().last_error
        imu.feed(encode_filter_quaternion(level, valid=False) + accel_gyro, 1.02)
        stats = imu.stats()
        assert (stats.quat_invalid, stats.received, stats.malformed) == (1, 2, 0)
        assert "flagged invalid by the device" in stats.last_error     # newer than the checksum failure
        assert imu.latest()[0] == 1.0                                  # the orientation's age: going stale
        imu.feed(bytes(corrupt), 1.03)
        assert "checksum" in imu.stats().last_error


def test_a_port_that_cannot_open_names_itself():
    with pytest.raises(BridgeError, match=r"/dev/does-not-exist.*115200"):
        SerialImu("/dev/does-not-exist", 115200)


def test_a_port_that_fails_while_reading_is_counted_not_raised_and_close_returns():
    pty = PtyPair()
    imu = SerialImu(pty.path, reopen_s=0.05)
    pty.close()                                   # the device goes away under the reader
    wait_for(lambda: imu.stats().io_errors >= 1, "the read failure to be counted")
    assert imu.stats().last_error
    started = time.monotonic()
    imu.close()
    imu.close()
    assert time.monotonic() - started < 1.5


def test_emulator_entry_point_writes_to_a_pyserial_url(capsys):
    assert main(["--port", "loop://", "--rate-hz", "1000", "--duration-s", "0.05"]) == 0
    assert "samples written" in capsys.readouterr().out


def test_emulator_on_a_port_that_cannot_open_says_so_in_one_line(capsys):
    assert main(["--port", "/dev/does-not-exist"]) == 2   # a traceback until 2026-12-25
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot open --port /dev/does-not-exist" in err[0]


@pytest.mark.parametrize("flag, value", [("--rate-hz", "0"), ("--rate-hz", "nan"), ("--rate-hz", "inf"),
                                         ("--rate-hz", "1e9"), ("--duration-s", "-1"), ("--duration-s", "nan")])
def test_emulator_flags_out_of_range_are_refused_at_parse(flag, value, capsys):
    # ValueError and ZeroDivisionError tracebacks, or 0 samples and exit 0, until 2026-12-25
    with pytest.raises(SystemExit) as exit_:
        main(["--port", "loop://", flag, value])
    assert exit_.value.code == 2 and f"argument {flag}: expected" in capsys.readouterr().err
