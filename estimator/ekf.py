"""Error-state EKF on SO(3) x R^12: IMU propagation, leg-odometry and attitude updates.

Nominal state: orientation R (base -> world), velocity v and position p (world), gyro bias
b_g and accelerometer bias b_a (IMU = base frame). The filter's state is the error
dx = (dtheta, dv, dp, db_g, db_a) with R_true = R Exp(dtheta): it is zero after every update,
when it is folded into the nominal state. The error obeys the model linearised about the nominal
state, so a linear filter carries it: filterpy's KalmanFilter keeps the error covariance and
does the Joseph-form update; this module supplies F, Q, H and the residuals (the EKF's part).

Measurements:
- leg odometry: a standing foot i does not move, so the base velocity in the base frame is
  -(J_i q̇ + (w_m - b_g) x r_i). With z_i = -(J_i q̇ + w_m x r_i), h_i = R^T v + r_i x b_g.
- attitude (optional): the IMU's own orientation output, residual Log(R^T R_imu).
Each 3-row block (a foot, the attitude) is gated on its own normalised innovation before the joint
update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from filterpy.kalman import KalmanFilter

GRAVITY = np.array([0.0, 0.0, -9.81])
N_X = 15
TH, V, P, BG, BA = (slice(3 * i, 3 * i + 3) for i in range(5))


@dataclass(frozen=True, slots=True)
class FilterNoise:
    """Noise model. Densities are per sqrt(Hz); they include the error of sampling the IMU once per
    control tick (a walking robot's acceleration changes within 20 ms), hence far above a datasheet's."""

    gyro_noise: float = 0.01             # rad/s/sqrt(Hz)
    accel_noise: float = 0.6             # m/s^2/sqrt(Hz)
    gyro_bias_walk: float = 1.0e-4       # rad/s/sqrt(s)
    accel_bias_walk: float = 1.0e-3      # m/s^2/sqrt(s)
    position_noise: float = 0.001        # m/sqrt(s), unmodelled position error
    leg_velocity_std: float = 0.05       # m/s, one standing foot's velocity measurement, per axis
    attitude_roll_pitch_std: float = 0.01  # rad, the IMU's attitude output; 0 = do not use it
    attitude_yaw_std: float = 0.02       # rad; 0 = do not use the IMU's yaw (the filter then integrates the gyro)
    initial_attitude_std: float = 0.05   # rad
    initial_velocity_std: float = 0.1    # m/s
    initial_gyro_bias_std: float = 0.01  # rad/s
    initial_accel_bias_std: float = 0.1  # m/s^2

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"estimator noise {name}: expected a finite value >= 0, got {value}")
        for name in ("gyro_noise", "accel_noise", "leg_velocity_std", "initial_attitude_std",
                     "initial_velocity_std"):
            if getattr(self, name) <= 0:
                raise ValueError(f"estimator noise {name}: expected > 0, got {getattr(self, name)}")


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# skew(r) for a batch of vectors in one product: skew(r)[i, j] = -eps[i, j, k] r[k]
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_SKEW_OF = -_EPS.transpose(2, 0, 1).reshape(3, 9)


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = q_wxyz
    return pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w >= 0."""
    x, y, z, w = pin.Quaternion(r).coeffs()
    return np.array([w, x, y, z]) if w >= 0 else np.array([-w, -x, -y, -z])


@dataclass(slots=True)
class Measurement:
    """Fixed slots of three rows each: one per foot, then the attitude. `offered` says which hold data."""

    residual: np.ndarray   # (slots, 3)
    h: np.ndarray          # (slots, 3, 15)
    r: np.ndarray          # (slots, 3) diagonal of the noise covariance
    dims: np.ndarray       # (slots,) informative rows (the attitude without yaw has two)
    offered: np.ndarray    # (slots,) bool


class LegOdometryEKF:
    """The filter itself: no kinematics, no contact logic, no I/O."""

    def __init__(self, noise: FilterNoise) -> None:
        self.noise = noise
        self.kf = KalmanFilter(dim_x=N_X, dim_z=3)
        self.kf.inv = np.linalg.inv  # filterpy's default; named because scipy's costs 4x more here
        self.kf.x = np.zeros(N_X)
        self.rot = np.eye(3)
        self.vel = np.zeros(3)
        self.pos = np.zeros(3)
        self.gyro_bias = np.zeros(3)
        self.accel_bias = np.zeros(3)
        n = noise
        self._q_rate = np.diag(np.concatenate([
            np.full(3, n.gyro_noise**2), np.full(3, n.accel_noise**2), np.full(3, n.position_noise**2),
            np.full(3, n.gyro_bias_walk**2), np.full(3, n.accel_bias_walk**2)]))
        self._attitude_r = np.array([n.attitude_roll_pitch_std**2] * 2 + [n.attitude_yaw_std**2 or 1.0])
        self._f = np.eye(N_X)  # the transition matrix, refilled every step
        self.reset(np.eye(3), np.zeros(3))

    def measurement_buffer(self, n_feet: int) -> Measurement:
        """Slots for `n_feet` legs and the attitude, refilled by `fill_*` every tick."""
        n = self.noise
        k = n_feet + 1
        h = np.zeros((k, 3, N_X))
        r = np.ones((k, 3))
        r[:n_feet] = n.leg_velocity_std**2
        h[n_feet, :, TH] = np.eye(3)
        yaw = n.attitude_yaw_std > 0
        r[n_feet] = [n.attitude_roll_pitch_std**2, n.attitude_roll_pitch_std**2, n.attitude_yaw_std**2 if yaw else 1.0]
        if not yaw:
            h[n_feet, 2] = 0.0  # the yaw row carries no information
        dims = np.full(k, 3)
        dims[n_feet] = 3 if yaw else 2
        return Measurement(np.zeros((k, 3)), h, r, dims, np.zeros(k, dtype=bool))

    def reset(self, rot: np.ndarray, pos: np.ndarray) -> None:
        n = self.noise
        self.rot, self.pos = rot.copy(), pos.copy()
        self.vel = np.zeros(3)
        self.gyro_bias = np.zeros(3)
        self.accel_bias = np.zeros(3)
        self.kf.x = np.zeros(N_X)
        self.kf.P = np.diag(np.concatenate([
            np.full(3, n.initial_attitude_std**2), np.full(3, n.initial_velocity_std**2), np.full(3, 1e-6),
            np.full(3, n.initial_gyro_bias_std**2), np.full(3, n.initial_accel_bias_std**2)]))

    # -- propagation -----------------------------------------------------------------------
    def propagate(self, gyro: np.ndarray, accel: np.ndarray, dt: float) -> None:
        """Strapdown integration of one IMU sample held over `dt`."""
        omega = gyro - self.gyro_bias
        acc_b = accel - self.accel_bias
        rot = self.rot
        acc_w = rot @ acc_b + GRAVITY
        self.pos = self.pos + self.vel * dt + (0.5 * dt * dt) * acc_w
        self.vel = self.vel + acc_w * dt
        step = pin.exp3(omega * dt)
        self.rot = rot @ step
        f = self._f
        f[TH, TH] = step.T
        f[0, 9] = f[1, 10] = f[2, 11] = -dt
        f[V, TH] = rot @ skew(acc_b * -dt)
        f[V, BA] = rot * -dt
        f[6, 3] = f[7, 4] = f[8, 5] = dt
        self.kf.predict(F=f, Q=self._q_rate * dt)

    # -- measurements ----------------------------------------------------------------------
    def fill_legs(self, m: Measurement, foot_pos: np.ndarray, foot_vel: np.ndarray, gyro: np.ndarray,
                  stance: np.ndarray) -> None:
        """Feet at base-frame `foot_pos` (n, 3), moving at `foot_vel` = J q̇ relative to the base; the
        `stance` ones are offered."""
        n = len(foot_pos)
        rot_t = self.rot.T
        v_body = rot_t @ self.vel
        omega = gyro - self.gyro_bias
        # z - h = -(J q̇ + w_m x r) - (R^T v + r x b_g) = -(J q̇ + (w_m - b_g) x r + R^T v)
        m.residual[:n] = -(foot_vel + foot_pos @ skew(omega).T + v_body)
        h = m.h
        h[:n, :, TH] = skew(v_body)
        h[:n, :, V] = rot_t
        h[:n, :, BG] = (foot_pos @ _SKEW_OF).reshape(n, 3, 3)
        m.offered[:n] = stance

    def fill_attitude(self, m: Measurement, rot_measured: np.ndarray | None) -> None:
        """The IMU's orientation output (base frame), or None when it is missing or refused."""
        use = rot_measured is not None and self.noise.attitude_roll_pitch_std > 0
        m.offered[-1] = use
        if use:
            m.residual[-1] = pin.log3(self.rot.T @ rot_measured)

    def block_nis(self, m: Measurement) -> np.ndarray:
        """(slots,) normalised innovation squared of each slot against the current prior."""
        s = m.h @ self.kf.P @ m.h.transpose(0, 2, 1)
        s += m.r[:, :, None] * np.eye(3)
        y = m.residual[:, :, None]
        return (y * np.linalg.solve(s, y)).sum(axis=(1, 2))

    def update(self, m: Measurement, accept: np.ndarray) -> None:
        """One joint update with the accepted slots (bool (slots,))."""
        rows = np.repeat(accept, 3)
        residual = m.residual.reshape(-1)[rows]
        kf = self.kf
        kf.dim_z = len(residual)
        # The error state is zero before the update: the residual is the innovation y = z - H x.
        kf.update(residual, R=np.diag(m.r.reshape(-1)[rows]), H=m.h.reshape(-1, N_X)[rows])
        self._inject()

    def _inject(self) -> None:
        dx = self.kf.x
        self.rot = self.rot @ pin.exp3(dx[TH])
        self.vel = self.vel + dx[V]
        self.pos = self.pos + dx[P]
        self.gyro_bias = self.gyro_bias + dx[BG]
        self.accel_bias = self.accel_bias + dx[BA]
        self.kf.x = np.zeros(N_X)
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)

    def finite(self) -> bool:
        # any NaN or infinity in the covariance or the state spoils this one sum
        add = np.add.reduce
        return math.isfinite(add(self.kf.P, None) + add(self.rot, None) + add(self.vel) + add(self.pos)
                             + add(self.gyro_bias) + add(self.accel_bias))

    @property
    def velocity_std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.kf.P)[V], 0.0))
