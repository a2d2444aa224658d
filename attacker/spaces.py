"""How an applied attack acts on what the policy sees: the operator's command and the orientation.

(The third space, external forces, is applied by a sim bridge: `set_attack_forces`.)
"""

from __future__ import annotations

import math

import numpy as np


def rpy_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation yaw about z, then pitch about y, then roll about x (ZYX)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def with_orientation_error(quat_wxyz: np.ndarray, rpy_error: np.ndarray) -> np.ndarray:
    """The estimated orientation with an error rotation applied in the base frame: q ⊗ q_err."""
    if not np.any(rpy_error):
        return quat_wxyz
    w1, x1, y1, z1 = (float(v) for v in quat_wxyz)
    w2, x2, y2, z2 = rpy_quat(*(float(v) for v in rpy_error))
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
