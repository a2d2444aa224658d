"""ImuConfig from TOML tables, its errors, and every registered IMU source built from it (hw_bridge/imu_config.py)."""

from __future__ import annotations

import time
import tomllib

import numpy as np
import pytest

from bus.errors import ConfigError
from bus.inproc import InProcessTransport
from bus.messages import ImuSample
from bus.topics import key
from hw_bridge.imu_config import IMU_SOURCES, ImuConfig, imu_config_from, load_imu_config, make_imu_source
from hw_bridge.imu_emulated import PtyPair
from hw_bridge.imu_mip import FLIP_YZ, encode_imu_packet

WHERE = "configs/a1_hw.toml [imu]"


def test_a_full_table_builds_and_defaults_fill_the_rest():
    doc = tomllib.loads("""
        [imu]
        source = "mip_serial"
        port = "/dev/ttyACM0"
        baud = 921600
        rate_hz = 500.0
        stale_timeout_s = 0.02
        base_from_sensor = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]
    """)
    cfg = imu_config_from(doc, "configs/a1_hw.toml")
    assert (cfg.source, cfg.port, cfg.baud, cfg.rate_hz, cfg.stale_timeout_s) == ("mip_serial", "/dev/ttyACM0",
                                                                                  921600, 500.0, 0.02)
    np.testing.assert_array_equal(cfg.base_from_sensor, [[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    bus = load_imu_config({"source": "bus"}, WHERE)
    assert bus.baud == 115200 and bus.stale_timeout_s == 0.05
    np.testing.assert_array_equal(bus.base_from_sensor, FLIP_YZ)


def test_the_table_may_sit_under_can_but_not_in_both_places():
    assert imu_config_from({"can": {"imu": {"source": "bus"}}}, "run.toml").source == "bus"
    with pytest.raises(ConfigError, match=r"both \[imu\] and \[can.imu\]"):
        imu_config_from({"imu": {"source": "bus"}, "can": {"imu": {"source": "bus"}}}, "run.toml")
    with pytest.raises(ConfigError, match=r"run.toml: missing required section \[can.imu\]"):
        imu_config_from({"can": {}}, "run.toml")


@pytest.mark.parametrize(("table", "message"), [
    ({"source": "spi"}, r"\[imu\]\.source: expected one of \['bus', 'mip_serial'\], got 'spi'"),
    ({"source": "mip_serial"}, r"\[imu\]: port: expected a serial device or pyserial URL .*, got ''"),
    ({"source": "bus", "baud": "fast"}, r"\[imu\]\.baud: expected an integer, got 'fast'"),
    ({"source": "bus", "rate_hz": 0.0}, r"rate_hz: expected a rate in \(0, 10000\] Hz, got 0.0"),
    ({"source": "bus", "rate_hz": 100.0, "stale_timeout_s": 0.005},
     r"stale_timeout_s: expected longer than one sample period \(0.01 s\) and at most 1 s, got 0.005"),
    ({"source": "bus", "base_from_sensor": [[1, 0, 0], [0, 1, 0]]}, r"base_from_sensor: expected shape \(3, 3\)"),
    ({"source": "bus", "base_from_sensor": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]},
     r"base_from_sensor: expected a rotation \(orthonormal rows, determinant \+1\)"),
    ({"source": "bus", "stale_timeout": 0.1}, r"unknown key\(s\) \['stale_timeout'\]"),
])
def test_errors_name_the_key_what_was_expected_and_what_came(table, message):
    with pytest.raises(ConfigError, match=message):
        load_imu_config(table, WHERE)


def test_an_unknown_source_is_refused_by_the_registry_with_the_valid_names():
    cfg = ImuConfig(source="bus")
    object.__setattr__(cfg, "source", "i2c")
    with pytest.raises(ConfigError, match=r"imu.source: expected one of \['bus', 'mip_serial'\], got 'i2c'"):
        make_imu_source(cfg, None, "a1")


def test_source_bus_needs_a_transport():
    with pytest.raises(ConfigError, match="expected a transport"):
        make_imu_source(ImuConfig(source="bus"), None, "a1")


@pytest.mark.parametrize("source", sorted(IMU_SOURCES))
def test_every_registered_source_builds_from_config_reads_and_closes_twice(source):
    """The conformance test of the IMU source registry: latest() is None, then a level reading, then close()."""
    with PtyPair() as pty, InProcessTransport() as bus:
        cfg = load_imu_config({"source": source, "port": pty.path} if source == "mip_serial" else {"source": source},
                              WHERE)
        imu = make_imu_source(cfg, bus, "a1")
        try:
            assert imu.latest() is None
            if source == "bus":
                bus.publish(key("a1", "imu"), ImuSample(t=0.0, tick=0, quat=np.array([1.0, 0, 0, 0]),
                                                        gyro=np.zeros(3), accel=np.array([0, 0, 9.80665]),
                                                        source="test", seq=0))
            else:
                pty.write(encode_imu_packet(np.array([0.0, 0.0, -1.0]), np.zeros(3), np.array([1.0, 0, 0, 0])))
            reading = _eventually(imu.latest)
            t, quat, gyro, accel = reading
            assert isinstance(t, float) and quat.shape == (4,) and gyro.shape == (3,) and accel.shape == (3,)
            np.testing.assert_allclose(accel, [0.0, 0.0, 9.80665], atol=1e-5)
            assert imu.stats().received == 1
        finally:
            imu.close()
            imu.close()


def _eventually(get, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while (value := get()) is None:
        assert time.monotonic() < deadline, "no reading within 5 s"
        time.sleep(0.002)
    return value
