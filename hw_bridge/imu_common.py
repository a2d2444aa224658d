"""What every IMU source shares: the newest sample behind a lock, its age, the counters, quaternion maths.

An IMU source (the `ImuSource` protocol of hw_bridge/imu_source.py) answers `latest()` with
`(t, quat_wxyz, gyro, accel)` or None, and `close()`. `t` is the receiver's monotonic clock when
the sample arrived; quaternions are (w, x, y, z), the base's orientation in the world (z up);
gyro in rad/s and accel (specific force, +9.81 z at rest) in m/s² in the base frame
(x forward, y left, z up). docs/imu.md.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Reading = tuple[float, np.ndarray, np.ndarray, np.ndarray]
STANDARD_GRAVITY = 9.80665  # m/s² per g, as the MIP DCP scales accelerations


@dataclass(frozen=True, slots=True)
class ImuStats:
    """Counters of one IMU source since it started (zeros where a source has no such thing)."""

    source: str              # what it reads: "bus:locokit/a1/imu", "mip:/dev/ttyACM0"
    received: int            # samples accepted
    malformed: int           # samples or packets refused: undecodable, bad field layout, not a rotation
    checksum_errors: int     # wire packets whose checksum failed (serial only)
    discarded_bytes: int     # bytes skipped while looking for a packet start (serial only)
    lost: int                # samples missing from the sender's sequence (bus only)
    nonfinite: int           # samples with a NaN or infinite value (passed on: the watchdog trips on them)
    quat_invalid: int        # quaternions the device itself flagged invalid, ignored (serial only)
    io_errors: int           # failures of the port itself (serial only; it is reopened)
    age_s: float             # since the newest sample arrived (inf: none yet)
    stale: bool              # age_s above the source's stale timeout
    last_error: str          # the newest refusal's reason ('' none)


class LatestImu:
    """The newest reading, thread-safe: the receiving thread puts, the bridge's tick gets."""

    def __init__(self, stale_timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(stale_timeout_s) and stale_timeout_s > 0):
            raise ValueError(f"stale_timeout_s: expected a finite value > 0 s, got {stale_timeout_s!r}")
        self.stale_timeout_s = stale_timeout_s
        self.clock = clock
        self._lock = threading.Lock()
        self._reading: Reading | None = None

    def put(self, reading: Reading) -> None:
        with self._lock:
            self._reading = reading

    def get(self) -> Reading | None:
        with self._lock:
            return self._reading

    def age_s(self, now: float | None = None) -> float:
        reading = self.get()
        if reading is None:
            return math.inf
        return (self.clock() if now is None else now) - reading[0]

    def is_stale(self, now: float | None = None) -> bool:
        return self.age_s(now) > self.stale_timeout_s


class NewestReading:
    """What every IMU source answers from its `LatestImu` (held in `self._latest`): the newest reading, its age."""

    _latest: LatestImu

    def latest(self) -> Reading | None:
        return self._latest.get()

    def age_s(self, now: float | None = None) -> float:
        return self._latest.age_s(now)

    def is_stale(self, now: float | None = None) -> bool:
        return self._latest.is_stale(now)
