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
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from filterpy.kalman import KalmanFilter
from scipy.linalg.lapack import dgesv, dposv

from estimator import kernels

# This runs every control tick on 3-vectors and 3x3 blocks, where numpy's cost is its per-call overhead, not
# arithmetic: the loops around filterpy's predict and update run compiled (estimator/kernels.py).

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


def all_finite(*arrays: np.ndarray) -> bool:
    """No NaN or infinity in any of these 1-D float arrays."""
    return all(kernels.finite(a) for a in arrays)


quat_to_matrix = kernels.quat_to_matrix   # (w, x, y, z), normalised first


@dataclass(slots=True)
class Measurement:
    """Fixed slots of three rows each: one per foot, then the attitude. `offered` says which hold data.

    `r` is fixed once the buffer is built: the `selections` derived from it are kept."""

    residual: np.ndarray   # (slots, 3)
    h: np.ndarray          # (slots, 3, 15)
    r: np.ndarray          # (slots, 3) diagonal of the noise covariance
    dims: np.ndarray       # (slots,) informative rows (the attitude without yaw has two)
    offered: np.ndarray    # (slots,) bool
    selections: dict = field(init=False)   # accepted slots (tuple of bool) -> (row indices, R)

    def __post_init__(self) -> None:
        self.selections = {}

    def select(self, accept: tuple[bool, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the accepted slots in the (slots * 3)-row stack, and their noise covariance."""
        rows = np.flatnonzero(np.repeat(accept, 3))
        return rows, np.diag(self.r.reshape(-1)[rows])


class LegOdometryEKF:
    """The filter itself: no kinematics, no contact logic, no I/O."""

    def __init__(self, noise: FilterNoise) -> None:
        self.noise = noise
        self.kf = KalmanFilter(dim_x=N_X, dim_z=3)
        self.kf.inv = self._inverse
        self._eye: dict[int, np.ndarray] = {}   # identity matrices by size, for the inverse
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
        self._dt = math.nan    # the dt that F's dt entries and Q (`_q`) are for
        self._q = self._q_rate
        self.reset(np.eye(3), np.zeros(3))

    def _inverse(self, s: np.ndarray) -> np.ndarray:
        # S = H P H^T + R is symmetric positive definite: Cholesky (LAPACK's dposv against the identity) inverts
        # it for a fifth less than LU, and called directly it skips np.linalg.inv's ~4 us of argument checks.
        # One it refuses goes to LU (dgesv, what np.linalg.inv runs), which fails where np.linalg.inv would.
        eye = self._eye.get(len(s))
        if eye is None:
            eye = self._eye[len(s)] = np.eye(len(s))
        x, info = dposv(s, eye)[1:]
        if info != 0:
            x, info = dgesv(s, eye)[2:]
            if info > 0:
                raise np.linalg.LinAlgError("Singular matrix")
        return x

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
        f = self._f
        if dt != self._dt:  # the dt entries of F and Q only change with dt, the same from one tick to the next
            f[0, 9] = f[1, 10] = f[2, 11] = -dt
            f[6, 3] = f[7, 4] = f[8, 5] = dt
            self._q = self._q_rate * dt  # filterpy reads Q and never writes it, so it is kept for the next step
            self._dt = dt
        self.rot, self.vel, self.pos = kernels.strapdown(self.rot, self.vel, self.pos, gyro, self.gyro_bias, accel,
                                                         self.accel_bias, dt, f)
        self.kf.predict(F=f, Q=self._q)

    # -- measurements ----------------------------------------------------------------------
    def fill_legs(self, m: Measurement, foot_pos: np.ndarray, foot_vel: np.ndarray, gyro: np.ndarray,
                  stance: np.ndarray) -> None:
        """Feet at base-frame `foot_pos` (n, 3), moving at `foot_vel` = J q̇ relative to the base; the
        `stance` ones are offered."""
        # z - h = -(J q̇ + w_m x r) - (R^T v + r x b_g) = -(J q̇ + (w_m - b_g) x r + R^T v)
        kernels.fill_legs(foot_pos, foot_vel, self.rot, self.vel, gyro - self.gyro_bias, m.residual, m.h)
        m.offered[:len(foot_pos)] = stance

    def fill_attitude(self, m: Measurement, rot_measured: np.ndarray | None) -> None:
        """The IMU's orientation output (base frame), or None when it is missing or refused."""
        use = rot_measured is not None and self.noise.attitude_roll_pitch_std > 0
        m.offered[-1] = use
        if use:
            m.residual[-1] = pin.log3(self.rot.T.dot(rot_measured))

    def block_nis(self, m: Measurement) -> np.ndarray:
        """Normalised innovation squared of each slot against the current prior, one per slot (NaN for a slot
        not offered, infinity for one whose innovation covariance is singular)."""
        nis = np.empty(len(m.offered))
        kernels.block_nis(m.h, self.kf.P, m.r, m.residual, m.offered, nis)
        return nis

    def update(self, m: Measurement, accept: np.ndarray) -> None:
        """One joint update with the accepted slots (a bool per slot)."""
        key = tuple(accept.tolist())
        selected = m.selections.get(key)
        if selected is None:
            selected = m.selections[key] = m.select(key)
        rows, r = selected
        kf = self.kf
        kf.dim_z = len(rows)
        # The error state is zero before the update: the residual is the innovation y = z - H x.
        kf.update(m.residual.ravel()[rows], R=r, H=m.h.reshape(-1, N_X).take(rows, axis=0))  # take: half of [rows]
        self.rot, self.vel, self.pos, self.gyro_bias, self.accel_bias = kernels.inject(
            self.rot, self.vel, self.pos, self.gyro_bias, self.accel_bias, kf.x, kf.P)

    def finite(self) -> bool:
        return kernels.state_finite(self.kf.P, self.rot, self.vel, self.pos, self.gyro_bias, self.accel_bias)

    @property
    def velocity_std(self) -> np.ndarray:
        return kernels.velocity_std(self.kf.P)
