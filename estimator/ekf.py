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

# This runs every control tick on 3-vectors and 3x3 blocks, where numpy's cost is its per-call overhead, not
# arithmetic: small products use ndarray.dot (half the cost of @ here) and short vector arithmetic runs on
# Python floats.

GRAVITY_Z = -9.81  # m/s^2, world z up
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
    """skew(v) @ u = v x u; Pinocchio's costs a seventh of building the matrix in numpy."""
    return pin.skew(v)


# skew(r) for a batch of vectors in one product: skew(r)[i, j] = -eps[i, j, k] r[k]
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_SKEW_OF = -_EPS.transpose(2, 0, 1).reshape(3, 9)


def all_finite(*arrays: np.ndarray) -> bool:
    """No NaN or infinity in any of these small arrays: either spoils their sum, taken on Python floats (which
    costs less than numpy's reduce for a few values)."""
    total = 0.0
    for a in arrays:
        total += sum(a.ravel().tolist())
    return math.isfinite(total)


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = q_wxyz.tolist()
    return pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()


@dataclass(slots=True)
class Measurement:
    """Fixed slots of three rows each: one per foot, then the attitude. `offered` says which hold data.

    `r` is fixed once the buffer is built: what is derived from it (`r_rows`, `upper`, `selections`) is kept."""

    residual: np.ndarray   # (slots, 3)
    h: np.ndarray          # (slots, 3, 15)
    r: np.ndarray          # (slots, 3) diagonal of the noise covariance
    dims: np.ndarray       # (slots,) informative rows (the attitude without yaw has two)
    offered: np.ndarray    # (slots,) bool
    r_rows: list = field(init=False)       # r as Python floats
    upper: np.ndarray = field(init=False)  # (slots, 6) flat indices of each slot's upper triangle in H P H^T
    selections: dict = field(init=False)   # accepted slots (tuple of bool) -> (row indices, R)

    def __post_init__(self) -> None:
        self.r_rows = self.r.tolist()
        k = 3 * len(self.r)
        first = 3 * np.arange(len(self.r))[:, None]
        row, col = np.triu_indices(3)
        self.upper = (first + row) * k + first + col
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
        (gx, gy, gz), (bx, by, bz) = gyro.tolist(), self.gyro_bias.tolist()
        (ax, ay, az), (cx, cy, cz) = accel.tolist(), self.accel_bias.tolist()
        ax, ay, az = ax - cx, ay - cy, az - cz  # specific force, base frame
        rot = self.rot
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot.tolist()
        wx = r00 * ax + r01 * ay + r02 * az  # acceleration, world frame
        wy = r10 * ax + r11 * ay + r12 * az
        wz = r20 * ax + r21 * ay + r22 * az + GRAVITY_Z
        (vx, vy, vz), (px, py, pz) = self.vel.tolist(), self.pos.tolist()
        half_dt2 = 0.5 * dt * dt
        self.pos = np.array([px + vx * dt + half_dt2 * wx, py + vy * dt + half_dt2 * wy, pz + vz * dt + half_dt2 * wz])
        self.vel = np.array([vx + wx * dt, vy + wy * dt, vz + wz * dt])
        step = pin.exp3(np.array([(gx - bx) * dt, (gy - by) * dt, (gz - bz) * dt]))
        self.rot = rot.dot(step)
        f = self._f
        if dt != self._dt:  # the dt entries of F and Q only change with dt, the same from one tick to the next
            f[0, 9] = f[1, 10] = f[2, 11] = -dt
            f[6, 3] = f[7, 4] = f[8, 5] = dt
            self._q = self._q_rate * dt  # filterpy reads Q and never writes it, so it is kept for the next step
            self._dt = dt
        f[TH, TH] = step.T
        f[V, TH] = rot.dot(skew(np.array([-dt * ax, -dt * ay, -dt * az])))
        f[V, BA] = rot * -dt
        self.kf.predict(F=f, Q=self._q)

    # -- measurements ----------------------------------------------------------------------
    def fill_legs(self, m: Measurement, foot_pos: np.ndarray, foot_vel: np.ndarray, gyro: np.ndarray,
                  stance: np.ndarray) -> None:
        """Feet at base-frame `foot_pos` (n, 3), moving at `foot_vel` = J q̇ relative to the base; the
        `stance` ones are offered."""
        n = len(foot_pos)
        rot_t = self.rot.T
        v_body = self.vel.dot(self.rot)  # R^T v
        omega = gyro - self.gyro_bias
        # z - h = -(J q̇ + w_m x r) - (R^T v + r x b_g) = -(J q̇ + (w_m - b_g) x r + R^T v)
        # r skew(w) = -(w x r) row by row: the same sum without the final negation
        np.subtract(foot_pos.dot(skew(omega)) - foot_vel, v_body, out=m.residual[:n])
        h = m.h
        h[:n, :, TH] = skew(v_body)
        h[:n, :, V] = rot_t
        h[:n, :, BG] = foot_pos.dot(_SKEW_OF).reshape(n, 3, 3)
        m.offered[:n] = stance

    def fill_attitude(self, m: Measurement, rot_measured: np.ndarray | None) -> None:
        """The IMU's orientation output (base frame), or None when it is missing or refused."""
        use = rot_measured is not None and self.noise.attitude_roll_pitch_std > 0
        m.offered[-1] = use
        if use:
            m.residual[-1] = pin.log3(self.rot.T.dot(rot_measured))

    def block_nis(self, m: Measurement) -> list[float]:
        """Normalised innovation squared of each slot against the current prior, one per slot (NaN for a slot
        not offered)."""
        h = m.h.reshape(-1, N_X)
        # every row against every other in two BLAS products, which cost less than the batched per-slot ones;
        # the slots' diagonal blocks are taken out of it
        hph = h.dot(self.kf.P).dot(h.T).take(m.upper).tolist()
        # y^T S^-1 y = y^T adj(S) y / det(S) with S symmetric, on Python floats: for five 3x3 blocks this
        # costs less than one batched np.linalg.solve, and the gate reads the values as Python floats anyway.
        nis = []
        for offered, (a, b, c, e, f, i), (ra, re, ri), (x, y, z) in zip(m.offered.tolist(), hph, m.r_rows,
                                                                        m.residual.tolist(), strict=True):
            if not offered:
                nis.append(math.nan)
                continue
            a, e, i = a + ra, e + re, i + ri
            c00, c01, c02 = e * i - f * f, c * f - b * i, b * f - c * e  # the cofactors (= adj(S))
            c11, c12, c22 = a * i - c * c, b * c - a * f, a * e - b * b
            det = a * c00 + b * c01 + c * c02
            if det == 0.0:
                raise np.linalg.LinAlgError("Singular matrix")
            quad = x * x * c00 + y * y * c11 + z * z * c22 + 2.0 * (x * y * c01 + x * z * c02 + y * z * c12)
            nis.append(quad / det)
        return nis

    def update(self, m: Measurement, accept) -> None:
        """One joint update with the accepted slots (a bool per slot)."""
        accept = tuple(accept)
        selected = m.selections.get(accept)
        if selected is None:
            selected = m.selections[accept] = m.select(accept)
        rows, r = selected
        kf = self.kf
        kf.dim_z = len(rows)
        # The error state is zero before the update: the residual is the innovation y = z - H x.
        kf.update(m.residual.ravel()[rows], R=r, H=m.h.reshape(-1, N_X).take(rows, axis=0))  # take: half of [rows]
        self._inject()

    def _inject(self) -> None:
        dx = self.kf.x
        self.rot = self.rot.dot(pin.exp3(dx[TH]))
        self.vel = self.vel + dx[V]
        self.pos = self.pos + dx[P]
        self.gyro_bias = self.gyro_bias + dx[BG]
        self.accel_bias = self.accel_bias + dx[BA]
        self.kf.x = np.zeros(N_X)
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)

    def finite(self) -> bool:
        return math.isfinite(np.add.reduce(self.kf.P, None)) and all_finite(
            self.rot, self.vel, self.pos, self.gyro_bias, self.accel_bias)

    @property
    def velocity_std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.kf.P.diagonal()[V], 0.0))
