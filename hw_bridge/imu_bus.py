"""`BusImu`: the IMU reading from `ImuSample`s on locokit/<robot_id>/imu, sent by an external IMU driver.

Each sample is stamped on arrival with this process's clock (on the delivering thread, as the
daemon stamps heartbeats), so `t` of `latest()` is comparable with the bridge's own reads no matter
whose clock the sender used. A payload that does not decode is counted by the inbox; a sample whose
quaternion is not a rotation is counted here and dropped; neither ever raises into the caller. A
non-finite value is passed on (and counted): the watchdog's non-finite rule is what acts on it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from bus import topics
from bus.errors import ConfigError
from bus.messages import ImuSample
from hw_bridge.imu_common import ImuStats, LatestImu, NewestReading

QUAT_NORM_TOLERANCE = 0.01   # the driver normalises; further from unit length than this is a broken sender


class BusImu(NewestReading):
    """`ImuSource` subscribed through the project's transport (in-process or Zenoh)."""

    def __init__(self, transport, robot_id: str, *, stale_timeout_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.key = topics.key(robot_id, "imu")
        self._clock = clock
        self._latest = LatestImu(stale_timeout_s, clock)
        self.received = 0
        self.rejected = 0       # decoded, but not a usable sample
        self.lost = 0           # gaps in the sender's seq
        self.restarts = 0       # seq went backwards: the driver restarted
        self.nonfinite = 0
        self.last_error = ""
        self._last_seq: int | None = None
        self._inbox = transport.subscribe(self.key, ImuSample, "latest")
        self._inbox.listener = self._on_sample

    @classmethod
    def from_config(cls, cfg, transport, robot_id: str, clock: Callable[[], float]) -> BusImu:
        """From an ImuConfig (hw_bridge/imu_config.py)."""
        if transport is None:
            raise ConfigError("imu.source 'bus': expected a transport to subscribe with, got None")
        return cls(transport, robot_id, stale_timeout_s=cfg.stale_timeout_s, clock=clock)

    def _on_sample(self, msg: ImuSample) -> None:
        try:
            t = self._clock()
            norm = float(np.linalg.norm(msg.quat))
            if math.isfinite(norm) and abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
                self._reject(f"seq {msg.seq}: quaternion of norm {norm:.4f} is not a rotation")
                return
            if self._last_seq is not None:
                if msg.seq > self._last_seq:
                    self.lost += msg.seq - self._last_seq - 1
                else:
                    self.restarts += 1
            self._last_seq = msg.seq
            quat = msg.quat / norm if math.isfinite(norm) else msg.quat
            if not (math.isfinite(norm) and np.all(np.isfinite(msg.gyro)) and np.all(np.isfinite(msg.accel))):
                self.nonfinite += 1
            self._latest.put((t, quat, msg.gyro, msg.accel))
            self.received += 1
        except Exception as exc:  # never into the delivering thread (Zenoh's, or the publisher's in process)
            self._reject(f"{type(exc).__name__}: {exc}")

    def _reject(self, why: str) -> None:
        self.rejected += 1
        self.last_error = why

    def stats(self) -> ImuStats:
        age = self._latest.age_s()
        return ImuStats(source=f"bus:{self.key}", received=self.received,
                        malformed=self._inbox.malformed + self.rejected, checksum_errors=0, discarded_bytes=0,
                        lost=self.lost, nonfinite=self.nonfinite, io_errors=0, age_s=age,
                        stale=age > self._latest.stale_timeout_s,
                        last_error=self.last_error or self._inbox.last_error)

    def close(self) -> None:
        """Stop taking samples (the transport is the caller's to close); safe to call twice."""
        self._inbox.listener = None

    def __enter__(self) -> BusImu:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
