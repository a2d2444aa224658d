"""Compiled inner loops of the ekf estimator (numba).

Every control tick the estimator works on 3-vectors, 3x3 blocks and a 15-state covariance. At that
size numpy's and Python's cost is per call, not arithmetic: done in numpy and Python floats, the
glue around filterpy and Pinocchio took about 70 of a 116 us update. These loops do the same
arithmetic compiled. Each has an explicit signature, so it is compiled when this module is
imported, not on the first tick, and numba caches the machine code in `__pycache__` (or its
user-wide cache where that is read-only), so only a fresh checkout pays the compile, a few
seconds once. filterpy still keeps the covariance (predict, Joseph-form update) and Pinocchio the
leg kinematics.

Arrays are float64 unless named otherwise; the 15-state error layout is ekf.py's
(dtheta, dv, dp, db_g, db_a). Each function that writes takes its output arrays as arguments.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

f8, i8, b1 = types.float64, types.int64, types.boolean
V1, V2, V3 = f8[:], f8[:, :], f8[:, :, :]   # arguments: any layout
C1, C2 = f8[::1], f8[:, ::1]                # what the functions return
_JIT = {"cache": True, "nogil": True, "boundscheck": False}

GRAVITY_Z = -9.81      # m/s^2, world z up
NEAR_SINGULAR = 1e-9   # |det J|, m^3/rad^3: a leg this close to stretched has no defined foot force
EXP_TAYLOR = 1e-4      # rad: below this angle exp3 takes its Taylor series (Pinocchio's threshold)


@njit(types.UniTuple(f8, 9)(f8, f8, f8), **_JIT)
def exp3(x: float, y: float, z: float):
    """Rodrigues' formula, the rotation matrix of rotation vector (x, y, z), row-major (as pinocchio.exp3)."""
    t2 = x * x + y * y + z * z
    t = math.sqrt(t2)
    if t > EXP_TAYLOR:
        ct, st = math.cos(t), math.sin(t)
        a, b = (1.0 - ct) / t2, st / t
    else:
        ct, a, b = 1.0 - 0.5 * t2, 0.5 - t2 / 24.0, 1.0 - t2 / 6.0
    return (ct + a * x * x, a * x * y - b * z, a * x * z + b * y,
            a * x * y + b * z, ct + a * y * y, a * y * z - b * x,
            a * x * z - b * y, a * y * z + b * x, ct + a * z * z)


@njit(C2(V2, types.UniTuple(f8, 9)), **_JIT)
def _times(rot, e):
    """A new matrix rot @ e, e a row-major 3x3 (exp3's)."""
    out = np.empty((3, 3))
    for i in range(3):
        r0, r1, r2 = rot[i, 0], rot[i, 1], rot[i, 2]
        for j in range(3):
            out[i, j] = r0 * e[j] + r1 * e[3 + j] + r2 * e[6 + j]
    return out


@njit(C2(V2, f8, f8, f8), **_JIT)
def rotate_by(rot, x: float, y: float, z: float):
    """A new matrix rot @ exp3((x, y, z))."""
    return _times(rot, exp3(x, y, z))


@njit(C2(V1), **_JIT)
def quat_to_matrix(q):
    """Rotation matrix of a (w, x, y, z) quaternion, normalised first."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    out[1, 0], out[1, 1], out[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    out[2, 0], out[2, 1], out[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return out


@njit(b1(V1), **_JIT)
def finite(a) -> bool:
    for v in a:  # noqa: SIM110 - numba compiles the loop, not all() over a generator
        if not math.isfinite(v):
            return False
    return True


@njit(b1(V2, V2, V1, V1, V1, V1), **_JIT)
def state_finite(cov, rot, vel, pos, gyro_bias, accel_bias) -> bool:
    """The filter's covariance and nominal state hold no NaN or infinity, and the covariance's diagonal is
    positive (a variance of 0 or below is no covariance: a step from a huge but finite input can leave one)."""
    for i in range(cov.shape[0]):
        if not cov[i, i] > 0.0:
            return False
        for j in range(cov.shape[1]):
            if not math.isfinite(cov[i, j]):
                return False
    for i in range(3):
        for j in range(3):
            if not math.isfinite(rot[i, j]):
                return False
        if not (math.isfinite(vel[i]) and math.isfinite(pos[i]) and math.isfinite(gyro_bias[i])
                and math.isfinite(accel_bias[i])):
            return False
    return True


@njit(types.void(V3, V2, V2), **_JIT)
def foot_forces(jacobian, tau_leg, out) -> None:
    """out[i] = -J_i^-T tau_i, the ground's force on foot i (base frame); NaN for a leg near singular."""
    for leg in range(jacobian.shape[0]):
        j = jacobian[leg]
        a, b, c = j[0, 0], j[0, 1], j[0, 2]
        d, e, f = j[1, 0], j[1, 1], j[1, 2]
        g, h, i = j[2, 0], j[2, 1], j[2, 2]
        c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g   # cofactors: J^-T = cof(J) / det(J)
        c10, c11, c12 = c * h - b * i, a * i - c * g, b * g - a * h
        c20, c21, c22 = b * f - c * e, c * d - a * f, a * e - b * d
        det = a * c00 + b * c01 + c * c02
        if not abs(det) > NEAR_SINGULAR:
            out[leg, 0] = out[leg, 1] = out[leg, 2] = np.nan
            continue
        k = -1.0 / det
        t0, t1, t2 = tau_leg[leg, 0], tau_leg[leg, 1], tau_leg[leg, 2]
        out[leg, 0] = k * (c00 * t0 + c01 * t1 + c02 * t2)
        out[leg, 1] = k * (c10 * t0 + c11 * t1 + c12 * t2)
        out[leg, 2] = k * (c20 * t0 + c21 * t1 + c22 * t2)


@njit(types.void(b1[:], V1, f8, f8, b1[:]), **_JIT)
def hysteresis(contact, force, on: float, off: float, out) -> None:
    """out: standing feet after vertical forces `force`; a NaN force keeps the foot's flag."""
    for i in range(len(contact)):
        f = force[i]
        out[i] = (contact[i] or f > on) and not f < off


@njit(types.Tuple((C2, C1, C1))(V2, V1, V1, V1, V1, V1, V1, f8, V2), **_JIT)
def strapdown(rot, vel, pos, gyro, gyro_bias, accel, accel_bias, dt: float, f):
    """One IMU sample held over `dt`: new (rot, vel, pos) arrays, and the blocks of F that depend on the state
    (dtheta <- dtheta, dv <- dtheta, dv <- db_a) written into `f`."""
    ax, ay, az = accel[0] - accel_bias[0], accel[1] - accel_bias[1], accel[2] - accel_bias[2]  # base frame
    wx = rot[0, 0] * ax + rot[0, 1] * ay + rot[0, 2] * az
    wy = rot[1, 0] * ax + rot[1, 1] * ay + rot[1, 2] * az
    wz = rot[2, 0] * ax + rot[2, 1] * ay + rot[2, 2] * az + GRAVITY_Z
    half_dt2 = 0.5 * dt * dt
    new_pos = np.array([pos[0] + vel[0] * dt + half_dt2 * wx, pos[1] + vel[1] * dt + half_dt2 * wy,
                        pos[2] + vel[2] * dt + half_dt2 * wz])
    new_vel = np.array([vel[0] + wx * dt, vel[1] + wy * dt, vel[2] + wz * dt])
    x, y, z = (gyro[0] - gyro_bias[0]) * dt, (gyro[1] - gyro_bias[1]) * dt, (gyro[2] - gyro_bias[2]) * dt
    e = exp3(x, y, z)
    new_rot = _times(rot, e)
    for i in range(3):
        for j in range(3):
            f[i, j] = e[3 * j + i]   # dtheta <- dtheta: step^T
    # dv <- dtheta: rot @ skew(-dt a); dv <- db_a: -dt rot
    sx, sy, sz = -dt * ax, -dt * ay, -dt * az
    for i in range(3):
        r0, r1, r2 = rot[i, 0], rot[i, 1], rot[i, 2]
        f[3 + i, 0] = r1 * sz - r2 * sy
        f[3 + i, 1] = r2 * sx - r0 * sz
        f[3 + i, 2] = r0 * sy - r1 * sx
        for j in range(3):
            f[3 + i, 12 + j] = -dt * rot[i, j]
    return new_rot, new_vel, new_pos


@njit(types.void(V2, V2, V2, V1, V1, V2, V3), **_JIT)
def fill_legs(foot_pos, foot_vel, rot, vel, omega, residual, h) -> None:
    """Each foot's leg-odometry residual and its H rows (see ekf.py): residual[i] = -(J q̇ + omega x r + R^T v),
    H = [skew(R^T v), R^T, 0, skew(r), 0]; `omega` is the gyro less its bias."""
    bx = vel[0] * rot[0, 0] + vel[1] * rot[1, 0] + vel[2] * rot[2, 0]   # R^T v
    by = vel[0] * rot[0, 1] + vel[1] * rot[1, 1] + vel[2] * rot[2, 1]
    bz = vel[0] * rot[0, 2] + vel[1] * rot[1, 2] + vel[2] * rot[2, 2]
    wx, wy, wz = omega[0], omega[1], omega[2]
    for k in range(foot_pos.shape[0]):
        rx, ry, rz = foot_pos[k, 0], foot_pos[k, 1], foot_pos[k, 2]
        residual[k, 0] = ry * wz - rz * wy - foot_vel[k, 0] - bx   # r x omega = -(omega x r)
        residual[k, 1] = rz * wx - rx * wz - foot_vel[k, 1] - by
        residual[k, 2] = rx * wy - ry * wx - foot_vel[k, 2] - bz
        hk = h[k]
        hk[0, 0], hk[0, 1], hk[0, 2] = 0.0, -bz, by
        hk[1, 0], hk[1, 1], hk[1, 2] = bz, 0.0, -bx
        hk[2, 0], hk[2, 1], hk[2, 2] = -by, bx, 0.0
        for i in range(3):
            for j in range(3):
                hk[i, 3 + j] = rot[j, i]
        hk[0, 9], hk[0, 10], hk[0, 11] = 0.0, -rz, ry
        hk[1, 9], hk[1, 10], hk[1, 11] = rz, 0.0, -rx
        hk[2, 9], hk[2, 10], hk[2, 11] = -ry, rx, 0.0


@njit(types.void(V3, V2, V2, V2, b1[:], V1), **_JIT)
def block_nis(h, cov, r, residual, offered, out) -> None:
    """out[s] = y_s^T S_s^-1 y_s with S_s = H_s P H_s^T + diag(r_s), per 3-row slot s; NaN where not offered."""
    n = cov.shape[0]
    hp = np.empty((3, n))
    for s in range(h.shape[0]):
        if not offered[s]:
            out[s] = np.nan
            continue
        hs = h[s]
        for i in range(3):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += hs[i, k] * cov[k, j]
                hp[i, j] = acc
        sm = np.empty(6)   # the upper triangle a b c / e f / i
        m = 0
        for i in range(3):
            for j in range(i, 3):
                acc = 0.0
                for k in range(n):
                    acc += hp[i, k] * hs[j, k]
                sm[m] = acc
                m += 1
        a, b, c, e, f, i = sm[0] + r[s, 0], sm[1], sm[2], sm[3] + r[s, 1], sm[4], sm[5] + r[s, 2]
        c00, c01, c02 = e * i - f * f, c * f - b * i, b * f - c * e   # adj(S), S symmetric
        c11, c12, c22 = a * i - c * c, b * c - a * f, a * e - b * b
        det = a * c00 + b * c01 + c * c02
        x, y, z = residual[s, 0], residual[s, 1], residual[s, 2]
        quad = x * x * c00 + y * y * c11 + z * z * c22 + 2.0 * (x * y * c01 + x * z * c02 + y * z * c12)
        out[s] = quad / det if det != 0.0 else np.inf   # a singular S: the gate refuses the slot


@njit(types.Tuple((i8, f8, i8, i8, i8))(b1[:], V1, i8[:], V2, i8, f8, f8, b1[:]), **_JIT)
def gate(offered, nis, dims, residual, n_feet: int, gate_nis: float, agreement: float, accept):
    """Which slots the update takes (into `accept`): offered ones within the NIS gate; with 3+ feet standing,
    a foot farther than `agreement` (m/s) from the standing feet's median velocity is refused too, even inside
    the gate (three outvote one that slips). Returns (informative rows taken, their NIS sum, slots gated,
    feet standing, feet taken)."""
    n_legs = 0
    for s in range(len(offered)):
        accept[s] = offered[s] and nis[s] <= gate_nis
        if s < n_feet and offered[s]:
            n_legs += 1
    if n_legs >= 3:
        med = np.empty(3)
        column = np.empty(n_legs)
        for ax in range(3):
            m = 0
            for s in range(n_feet):
                if offered[s]:
                    column[m] = residual[s, ax]
                    m += 1
            column.sort()   # NaN last, as np.sort
            med[ax] = 0.5 * (column[(n_legs - 1) // 2] + column[n_legs // 2])
        limit = agreement * agreement
        for s in range(n_feet):
            if accept[s]:
                dx, dy, dz = residual[s, 0] - med[0], residual[s, 1] - med[1], residual[s, 2] - med[2]
                accept[s] = dx * dx + dy * dy + dz * dz <= limit
    rows, total, gated, used = 0, 0.0, 0, 0
    for s in range(len(offered)):
        if accept[s]:
            rows += dims[s]
            total += nis[s]
            if s < n_feet:
                used += 1
        elif offered[s]:
            gated += 1
    return rows, total, gated, n_legs, used


@njit(types.Tuple((C2, C1, C1, C1, C1))(V2, V1, V1, V1, V1, V1, V2), **_JIT)
def inject(rot, vel, pos, gyro_bias, accel_bias, dx, cov):
    """Fold the error state `dx` into new nominal arrays (rot @ Exp(dtheta), the others added), zero `dx` and
    symmetrise `cov`, both in place (filterpy's own arrays)."""
    new_rot = rotate_by(rot, dx[0], dx[1], dx[2])
    new_vel, new_pos, new_bg, new_ba = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for i in range(3):
        new_vel[i] = vel[i] + dx[3 + i]
        new_pos[i] = pos[i] + dx[6 + i]
        new_bg[i] = gyro_bias[i] + dx[9 + i]
        new_ba[i] = accel_bias[i] + dx[12 + i]
    dx[:] = 0.0
    n = cov.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            m = 0.5 * (cov[i, j] + cov[j, i])
            cov[i, j] = cov[j, i] = m
    return new_rot, new_vel, new_pos, new_bg, new_ba


@njit(C1(V2), **_JIT)
def velocity_std(cov):
    """Standard deviation of the velocity error (the dv block's diagonal), m/s."""
    return np.array([math.sqrt(max(cov[3 + i, 3 + i], 0.0)) for i in range(3)])
