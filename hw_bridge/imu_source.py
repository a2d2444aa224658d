"""The IMU seam of the CAN bridge: whatever delivers the base's orientation, rate and specific force.

The bridge asks `latest()` once per read; a source that has nothing yet answers None, and the
bridge turns that, or a reading older than the config's `stale_timeout_s`, into a fault naming
the IMU (never a zero reading). Implementations: `BusImu` (ImuSample on locokit/<robot_id>/imu,
what the CAN emulator and an external IMU driver publish; hw_bridge/imu_bus.py), `SerialImu`
(a MIP device on a serial port; hw_bridge/imu_mip.py), both chosen by `[can.imu] source`
(hw_bridge/imu_config.py), and `ManualImu` below for tests and in-process emulators.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

Reading = tuple[float, np.ndarray, np.ndarray, np.ndarray]


class ImuSource(Protocol):
    def latest(self) -> Reading | None:
        """(t, quat_wxyz, gyro, accel) of the newest sample, or None before the first.

        t: the receiver's monotonic clock (time.monotonic) when the sample arrived, s; quat_wxyz: the base's
        orientation in the world (z up); gyro: base-frame angular rate, rad/s; accel: base-frame specific force,
        m/s² (+9.81 z at rest).
        """

    def close(self) -> None:
        """Stop receiving; safe to call twice."""


class ManualImu:
    """An ImuSource fed by its owner's `put()` (a test, or an emulator in the same process); thread-safe."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._reading: Reading | None = None

    def put(self, quat_wxyz: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
        reading = (self._clock(), np.array(quat_wxyz, dtype=float), np.array(gyro, dtype=float),
                   np.array(accel, dtype=float))
        with self._lock:
            self._reading = reading

    def latest(self) -> Reading | None:
        with self._lock:
            return self._reading

    def close(self) -> None:
        pass
