"""IMU error model: white noise plus a bias that starts random and walks (per axis).

The orientation output models the IMU's own attitude filter: the true orientation turned by
a small random rotation, with a slowly drifting yaw error (no magnetometer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bus import quaternion


@dataclass(frozen=True, slots=True)
class ImuNoise:
    """Defaults are of a consumer MEMS IMU (BMI088 class) sampled at 200 Hz."""

    gyro_noise_std: float = 0.004         # rad/s per sample
    gyro_bias_std: float = 0.005          # rad/s, initial bias
    gyro_bias_walk: float = 1.0e-4        # rad/s/sqrt(s)
    accel_noise_std: float = 0.03         # m/s^2 per sample
    accel_bias_std: float = 0.03          # m/s^2, initial bias
    accel_bias_walk: float = 1.0e-3       # m/s^2/sqrt(s)
    orientation_noise_std: float = 0.002  # rad per axis, per sample
    yaw_drift_walk: float = 1.0e-3        # rad/sqrt(s)
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if not isinstance(value, bool) and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"imu_noise.{name}: expected a finite value >= 0, got {value}")


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    s = math.sin(angle / 2)
    return np.array([math.cos(angle / 2), *(s * (c / angle) for c in v.tolist())])


class ImuModel:
    """Stateful error model; all randomness comes from the generator it is given."""

    def __init__(self, noise: ImuNoise, rng: np.random.Generator) -> None:
        self.noise = noise
        self._rng = rng
        n = noise
        # scales of measure()'s draw: bias walks and yaw drift (set per dt), gyro and accel noise, tilt
        self._scales = np.concatenate([np.zeros(7), np.full(3, n.gyro_noise_std), np.full(3, n.accel_noise_std),
                                       np.full(3, n.orientation_noise_std)])
        self._root_dt = math.nan   # the dt the walk scales are set for
        self.reset()

    def reset(self) -> None:
        n, rng = self.noise, self._rng
        on = 1.0 if n.enabled else 0.0
        self.gyro_bias = on * rng.normal(0.0, n.gyro_bias_std, 3)
        self.accel_bias = on * rng.normal(0.0, n.accel_bias_std, 3)
        self.yaw_error = 0.0

    def measure(
        self, quat_wxyz: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt_s: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noisy (quat, gyro, accel) from the true values; `dt_s` since the last sample."""
        n = self.noise
        if not n.enabled:
            return quat_wxyz.copy(), gyro.copy(), accel.copy()
        root_dt = math.sqrt(max(dt_s, 0.0))
        # One draw for all 16 normals (the same numbers, in the same order, as one call per term): this runs
        # every tick, and each call of the generator costs more than its arithmetic.
        if root_dt != self._root_dt:
            self._root_dt = root_dt
            self._scales[:3] = n.gyro_bias_walk * root_dt
            self._scales[3:6] = n.accel_bias_walk * root_dt
            self._scales[6] = n.yaw_drift_walk * root_dt
        z = self._rng.standard_normal(16) * self._scales
        self.gyro_bias = self.gyro_bias + z[0:3]
        self.accel_bias = self.accel_bias + z[3:6]
        self.yaw_error += z[6]
        gyro_m = gyro + self.gyro_bias + z[7:10]
        accel_m = accel + self.accel_bias + z[10:13]
        tilt = z[13:16]
        # The yaw error is about world z (left multiply); the small noise about the body axes.
        q = quaternion.multiply(quat_from_rotvec(np.array([0.0, 0.0, self.yaw_error])), quat_wxyz)
        q = quaternion.multiply(q, quat_from_rotvec(tilt))
        return q / np.linalg.norm(q), gyro_m, accel_m
