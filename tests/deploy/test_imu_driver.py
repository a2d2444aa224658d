"""locokit imu-driver: emulated MIP device -> pty -> SerialImu -> ImuSample -> bus -> BusImu (deploy/imu_driver.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from bus.errors import ConfigError
from bus.inproc import InProcessTransport
from deploy.imu_driver import driver_settings, run_imu_driver
from hw_bridge.imu_bus import BusImu
from hw_bridge.imu_config import ImuConfig
from hw_bridge.imu_emulated import EmulatedMipImu, PtyPair, still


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
