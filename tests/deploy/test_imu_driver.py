"""locokit imu-driver: emulated MIP device -> pty -> SerialImu -> ImuSample -> bus -> BusImu (deploy/imu_driver.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from bus.errors import ConfigError
from bus.inproc import InProcessTransport
from deploy.commands.imu_driver import main
from deploy.imu_driver import driver_settings, run_failure, run_imu_driver
from hw_bridge.imu_bus import BusImu
from hw_bridge.imu_config import ImuConfig
from hw_bridge.imu_emulated import EmulatedMipImu, PtyPair, still
from hw_bridge.imu_mip import encode_filter_quaternion, encode_imu_packet
from tests.waiting import wait_for

# The driver's own session: listens on a free port, so main() runs without a daemon to reach.
ALONE = '[bus.imu_driver]\nmode = "peer"\nlisten = ["tcp/127.0.0.1:0"]\n'


def run_in_thread(cfg: ImuConfig, bus, **kwargs) -> tuple[threading.Thread, dict]:
    result: dict = {}
    driver = threading.Thread(target=lambda: result.update(run_imu_driver(cfg, bus, "a1", **kwargs)))
    driver.start()
    return driver, result


def test_driver_publishes_what_the_device_measures_and_the_bus_imu_reads_it():
    motion = still(roll_rad=0.05)
    with PtyPair() as pty, InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        cfg = ImuConfig(source="bus", port=pty.path, rate_hz=500.0)
        stop = threading.Event()
        result: dict = {}
        driver = threading.Thread(target=lambda: result.update(run_imu_driver(cfg, bus, "a1", stop=stop)))
        driver.start()
        try:
            with EmulatedMipImu(pty.write, motion, rate_hz=500).start():
                deadline = time.monotonic() + 5.0
                while imu.stats().received < 20:
                    assert time.monotonic() < deadline, "the bus IMU got fewer than 20 samples in 5 s"
                    time.sleep(0.005)
        finally:
            stop.set()
            driver.join(timeout=5.0)
        _, quat, gyro, accel = imu.latest()
        q_want, _, a_want = motion(0.0)
        assert abs(abs(float(np.dot(quat, q_want))) - 1.0) < 1e-6
        np.testing.assert_allclose(accel, a_want, atol=1e-5)
        np.testing.assert_allclose(gyro, 0.0, atol=1e-9)
        assert result["published"] >= imu.stats().received and imu.stats().lost == 0
        assert result["key"] == "locokit/a1/imu" and result["stats"]["checksum_errors"] == 0


def test_driver_settings_come_from_the_run_config(tmp_path):
    run = tmp_path / "a1_hw.toml"
    run.write_text('robot_id = "a1"\n[bus.daemon]\nlisten = ["tcp/127.0.0.1:7447"]\n'
                   '[imu]\nsource = "bus"\nport = "/dev/ttyACM0"\n')
    robot_id, cfg, session = driver_settings(run, baud=921600)
    assert (robot_id, cfg.port, cfg.baud) == ("a1", "/dev/ttyACM0", 921600)
    assert session.connect == ("tcp/127.0.0.1:7447",)
    run.write_text('robot_id = "a1"\n[imu]\nsource = "bus"\n')
    with pytest.raises(ConfigError, match=r"\[imu\]\.port: expected the IMU's serial port \(or --port\)"):
        driver_settings(run)
    with pytest.raises(ConfigError, match=r"expected \[bus.imu_driver\] or \[bus.daemon\].listen"):
        driver_settings(run, port="/dev/ttyUSB0")


def test_driver_errors_name_the_table_the_imu_keys_live_in(tmp_path):
    run = tmp_path / "a1_hw.toml"
    run.write_text('robot_id = "a1"\n' + ALONE + '[can.imu]\nsource = "bus"\n')
    with pytest.raises(ConfigError, match=r"a1_hw.toml \[can.imu\]\.port: expected the IMU's serial port"):
        driver_settings(run)
    with pytest.raises(ConfigError, match=r"a1_hw.toml \[can.imu\] with --baud 20000000: baud: expected a baud "
                                          r"rate in 1..12000000, got 20000000"):
        driver_settings(run, port="/dev/ttyACM0", baud=20_000_000)


def _stream(pty, packet: bytes, n: int) -> None:
    """`n` copies of a packet, 5 ms apart, as a device streams."""
    for _ in range(n):
        pty.write(packet)
        time.sleep(0.005)


def test_nonfinite_readings_are_dropped_and_counted_and_a_run_that_published_none_fails():
    nan = encode_imu_packet(np.array([np.nan, 0.0, -1.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    with PtyPair() as pty, InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        stop = threading.Event()
        driver, result = run_in_thread(ImuConfig(source="bus", port=pty.path), bus, stop=stop)
        try:
            _stream(pty, nan, 20)
        finally:
            stop.set()
            driver.join(timeout=5.0)
        assert result["published"] == 0 and result["nonfinite"] >= 1 and imu.stats().received == 0
        assert result["failure"].startswith("published no samples")
        assert f"{result['nonfinite']} non-finite readings dropped" in result["failure"]


def test_a_reading_whose_quaternion_stopped_coming_is_dropped_as_stale_not_sent_as_fresh():
    accel_gyro = encode_imu_packet(np.array([0.0, 0.0, -1.0]), np.zeros(3))
    with PtyPair() as pty, InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        stop = threading.Event()
        driver, result = run_in_thread(ImuConfig(source="bus", port=pty.path), bus, stop=stop)
        try:
            time.sleep(0.1)                        # the driver's port is open before the device speaks
            pty.write(encode_filter_quaternion(np.array([1.0, 0.0, 0.0, 0.0])) + accel_gyro)
            wait_for(lambda: imu.stats().received == 1, "the sample with a quaternion", 5.0)
            time.sleep(0.06)                       # past stale_timeout_s (0.05) since the quaternion
            _stream(pty, accel_gyro, 5)
        finally:
            stop.set()
            driver.join(timeout=5.0)
        assert (result["published"], imu.stats().received) == (1, 1) and result["stale"] >= 1


def test_a_run_that_loses_the_device_for_most_of_it_fails():
    with PtyPair() as pty, InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        driver, result = run_in_thread(ImuConfig(source="bus", port=pty.path, rate_hz=500.0), bus, duration_s=1.0)
        try:
            with EmulatedMipImu(pty.write, still(), rate_hz=500).start():
                wait_for(lambda: imu.stats().received >= 5, "5 samples on the bus", 5.0)
        finally:                                   # the device stops: the rest of the second is silent
            driver.join(timeout=5.0)
        assert result["published"] >= 5 and result["silent_s"] > 0.5 * result["duration_s"]
        assert result["failure"].startswith("no fresh sample for")


@pytest.mark.parametrize(("published", "silent_s", "failed"), [(100, 0.4, ""), (100, 0.6, "no fresh sample for 0.6 s"),
                                                               (0, 0.0, "published no samples")])
def test_a_run_fails_when_silent_for_more_than_half_of_it_or_it_published_nothing(published, silent_s, failed):
    failure = run_failure(published, 0, 0, silent_s, 1.0, "")
    assert failure.startswith(failed) if failed else failure == ""


def test_the_command_exits_1_with_a_final_line_when_nothing_was_published(tmp_path, capsys):
    run = tmp_path / "a1_hw.toml"
    run.write_text('robot_id = "a1"\n' + ALONE + '[can.imu]\nsource = "bus"\nport = "loop://"\n')
    assert main(["--config", str(run), "--duration", "0.3"]) == 1
    out = capsys.readouterr()
    assert "0 samples to locokit/a1/imu" in out.out
    assert out.err.strip().splitlines()[-1].startswith("locokit imu-driver: failed: published no samples in 0.3 s")


def test_the_command_exits_0_for_a_run_that_streamed_throughout(tmp_path, capsys):
    with PtyPair() as pty, EmulatedMipImu(pty.write, still(), rate_hz=500).start():
        run = tmp_path / "a1_hw.toml"
        run.write_text('robot_id = "a1"\n' + ALONE + f'[can.imu]\nsource = "bus"\nport = "{pty.path}"\n')
        assert main(["--config", str(run), "--duration", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "dropped non-finite 0, stale 0" in out and not out.startswith("locokit imu-driver: 0 samples")
