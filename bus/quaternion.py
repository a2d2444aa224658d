"""The orientation convention every message carries, and its few operations.

A quaternion is (w, x, y, z), unit, and rotates base-frame vectors into the world frame (v_world = q v_base q*);
a rotation matrix R does the same (v_world = R v_base). The bridges, the estimator, the attacker and the daemon
all read and write orientations through these, so the convention is defined once, beside the messages.
The arithmetic runs on Python floats: for four numbers it costs a fraction of numpy's per-operation overhead,
with the same IEEE results.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Quat = np.ndarray | Sequence[float]


def _floats(q: Quat) -> list[float]:
    return q.tolist() if isinstance(q, np.ndarray) else [float(v) for v in q]


def multiply(a: Quat, b: Quat) -> np.ndarray:
    """The Hamilton product a ⊗ b (apply b, then a)."""
    w1, x1, y1, z1 = _floats(a)
    w2, x2, y2, z2 = _floats(b)
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def conjugate(q: Quat) -> np.ndarray:
    """The inverse rotation of a unit quaternion."""
    w, x, y, z = _floats(q)
    return np.array([w, -x, -y, -z])


def to_matrix(q: Quat) -> np.ndarray:
    """R of a unit quaternion, used as given (a non-unit one is not repaired)."""
    w, x, y, z = _floats(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def from_matrix(r: np.ndarray) -> np.ndarray:
    """The unit quaternion of a proper rotation matrix, w >= 0 (Eigen's conversion, as Pinocchio runs it)."""
    m = np.asarray(r, dtype=np.float64).tolist()
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0.0:
        t = math.sqrt(trace + 1.0)
        w = 0.5 * t
        t = 0.5 / t
        xyz = [(m[2][1] - m[1][2]) * t, (m[0][2] - m[2][0]) * t, (m[1][0] - m[0][1]) * t]
    else:
        i = 1 if m[1][1] > m[0][0] else 0
        i = 2 if m[2][2] > m[i][i] else i
        j, k = (i + 1) % 3, (i + 2) % 3
        t = math.sqrt(m[i][i] - m[j][j] - m[k][k] + 1.0)
        xyz = [0.0, 0.0, 0.0]
        xyz[i] = 0.5 * t
        t = 0.5 / t
        w = (m[k][j] - m[j][k]) * t
        xyz[j] = (m[j][i] + m[i][j]) * t
        xyz[k] = (m[k][i] + m[i][k]) * t
    x, y, z = xyz
    return np.array([w, x, y, z]) if w >= 0 else np.array([-w, -x, -y, -z])


def projected_gravity(q: Quat) -> np.ndarray:
    """Unit gravity (0, 0, -1) of the world in the base frame, used as given (a non-unit quaternion yields a
    non-unit vector rather than being silently repaired)."""
    return np.array(gravity_in_base(*_floats(q)))


def tilt_rad(q: Quat) -> float:
    """Angle between the base z axis and the world z axis (0 upright, pi upside down)."""
    cos_tilt = -gravity_in_base(*_floats(q))[2]
    return math.acos(max(-1.0, min(1.0, cos_tilt)))


def gravity_in_base(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """`projected_gravity` on four floats, as three: R^T (0, 0, -1) is minus the third row of R."""
    return (2.0 * (w * y - x * z), -2.0 * (y * z + w * x), 2.0 * (x * x + y * y) - 1.0)
