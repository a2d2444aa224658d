"""`BusImu`: the IMU reading from `ImuSample`s on locokit/<robot_id>/imu, sent by an external IMU driver.

Each sample is stamped on arrival with this process's clock (on the delivering thread, as the
daemon stamps heartbeats), so `t` of `latest()` is comparable with the bridge's own reads no matter
whose clock the sender used. A payload that does not decode is counted by the inbox; a sample whose
quaternion is not a rotation is counted here and dropped; neither ever raises into the caller. A
non-finite value is passed on (and counted): the watchdog's non-finite rule is what acts on it.
`seq` is followed for every decoded sample: gaps are `lost`, a decrease or an impossible jump a
restart, a repeat a dropped duplicate (docs/imu.md).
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
# A forward seq gap counts as samples lost only if the sender could have sent that many since the previous
# sample arrived: at the fastest rate a config allows (imu_config: rate_hz <= 10 kHz), plus slack for a
# burst the transport held back. Anything further is a new driver or a corrupt seq, not 4e18 lost samples.
MAX_SENDER_RATE_HZ = 10_000.0
SEQ_GAP_SLACK = 1000


class BusImu(NewestReading):
    """`ImuSource` subscribed through the project's transport (in-process or Zenoh)."""

    def __init__(self, transport, robot_id: str, *, stale_timeout_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.key = topics.key(robot_id, "imu")
        self._clock = clock
        self._latest = LatestImu(stale_timeout_s, clock)
        self.received = 0
        self.rejected = 0       # decoded, but not a usable sample
        self.lost = 0           # samples missing between two that arrived (gaps in the sender's seq)
        self.restarts = 0       # seq went backwards or jumped further than a sender could: a new driver
        self.duplicates = 0     # a seq that came again: dropped, the sample was already taken
        self.nonfinite = 0
        self.last_error = ""
        self._last_seq: int | None = None
        self._t_last_seq = -math.inf
        self._inbox_malformed_seen = 0   # the inbox's count at our newest refusal: which error is newer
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
            if not self._follow_seq(msg.seq, t):
                return
            norm = float(np.linalg.norm(msg.quat))
            if math.isfinite(norm) and abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
                self._reject(f"seq {msg.seq}: quaternion of norm {norm:.4f} is not a rotation")
                return
            quat = msg.quat / norm if math.isfinite(norm) else msg.quat
            if not (math.isfinite(norm) and np.all(np.isfinite(msg.gyro)) and np.all(np.isfinite(msg.accel))):
                self.nonfinite += 1
            self._latest.put((t, quat, msg.gyro, msg.accel))
            self.received += 1
        except Exception as exc:  # never into the delivering thread (Zenoh's, or the publisher's in process)
            self._reject(f"{type(exc).__name__}: {exc}")

    def _follow_seq(self, seq: int, t: float) -> bool:
        """Count what `seq` says about the stream; False for a duplicate, which is dropped.

        Runs before the sample is checked, so a refused sample is counted once (as refused), not also as lost.
        """
        last, t_last = self._last_seq, self._t_last_seq
        if last is not None and seq == last:
            self.duplicates += 1
            return False
        self._last_seq, self._t_last_seq = seq, t
        if last is None:
            return True
        gap = seq - last - 1
        if 0 <= gap <= SEQ_GAP_SLACK + max(0.0, t - t_last) * MAX_SENDER_RATE_HZ:
            self.lost += gap
        else:
            self.restarts += 1
        return True

    def _reject(self, why: str) -> None:
        self.rejected += 1
        self.last_error = why
        self._inbox_malformed_seen = self._inbox.malformed

    def stats(self) -> ImuStats:
        age = self._latest.age_s()
        return ImuStats(source=f"bus:{self.key}", received=self.received,
                        malformed=self._inbox.malformed + self.rejected, checksum_errors=0, discarded_bytes=0,
                        lost=self.lost, nonfinite=self.nonfinite, quat_invalid=0, io_errors=0, age_s=age,
                        stale=age > self._latest.stale_timeout_s,
                        last_error=self._newest_error())

    def _newest_error(self) -> str:
        if self._inbox.malformed > self._inbox_malformed_seen:   # a payload refused since our own refusal
            return self._inbox.last_error
        return self.last_error

    def close(self) -> None:
        """Stop taking samples (the transport is the caller's to close); safe to call twice."""
        self._inbox.listener = None

    def __enter__(self) -> BusImu:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
