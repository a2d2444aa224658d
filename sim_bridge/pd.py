"""The joint-level PD law, applied at the physics rate (the same law the MIT actuators run)."""

from __future__ import annotations

import numpy as np


def pd_torque(
    q: np.ndarray,
    dq: np.ndarray,
    q_des: np.ndarray,
    dq_des: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    tau_ff: np.ndarray,
    effort_limit_nm: np.ndarray,
) -> np.ndarray:
    """tau = kp (q_des - q) + kd (dq_des - dq) + tau_ff, clipped to ± the effort limit.

    Works on (..., n_joints) arrays, so the batched training environment uses it unchanged.
    """
    tau = kp * (q_des - q) + kd * (dq_des - dq) + tau_ff
    # the ufuncs, not np.clip: the same numbers without np.clip's Python layers, 4x per tick in the loop
    return np.minimum(np.maximum(tau, -effort_limit_nm), effort_limit_nm)
