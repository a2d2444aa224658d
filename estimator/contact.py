"""Foot contact from what a real robot measures: joint torques, through the leg Jacobian.

In a quasi-static leg the motors hold the ground's force on the foot: tau = -J^T f, so
f = -J^-T tau (base frame). Its component along the world vertical, with a hysteresis band,
says whether the foot stands. Swing-leg dynamics put a few newtons of apparent force on a
lifted foot, which is what the band is for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class ContactConfig:
    on_force_n: float     # vertical foot force above which a foot in swing counts as standing
    off_force_n: float    # below which a standing foot counts as lifted (<= on_force_n)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.on_force_n) and math.isfinite(self.off_force_n)
                and 0 <= self.off_force_n <= self.on_force_n):
            raise ValueError(f"contact: expected 0 <= off_force_n <= on_force_n, got off {self.off_force_n}, "
                             f"on {self.on_force_n}")


_NEAR_SINGULAR = 1e-9  # |det J|, m^3/rad^3: a leg this close to stretched is left to np.linalg


def foot_forces(jacobian: np.ndarray, tau_leg: np.ndarray) -> np.ndarray:
    """(n_feet, 3) ground force on each foot in the base frame from (n_feet, 3, 3) J and (n_feet, 3) tau.

    A singular leg (fully stretched) has no defined force: its row is NaN.
    """
    # f = -J^-T tau = -cof(J) tau / det(J), on Python floats: for a few 3x3 legs this costs less than one
    # batched np.linalg.solve. A leg near singular takes np.linalg's path, which decides what is singular.
    out = []
    for ((a, b, c), (d, e, f), (g, h, i)), (t0, t1, t2) in zip(jacobian.tolist(), tau_leg.tolist(), strict=True):
        c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g
        c10, c11, c12 = c * h - b * i, a * i - c * g, b * g - a * h
        c20, c21, c22 = b * f - c * e, c * d - a * f, a * e - b * d
        det = a * c00 + b * c01 + c * c02
        if not abs(det) > _NEAR_SINGULAR:
            return _foot_forces_solve(jacobian, tau_leg)
        k = -1.0 / det
        out.append([k * (c00 * t0 + c01 * t1 + c02 * t2), k * (c10 * t0 + c11 * t1 + c12 * t2),
                    k * (c20 * t0 + c21 * t1 + c22 * t2)])
    return np.array(out).reshape(tau_leg.shape)


def _foot_forces_solve(jacobian: np.ndarray, tau_leg: np.ndarray) -> np.ndarray:
    out = np.full(tau_leg.shape, np.nan)
    jt = np.swapaxes(jacobian, 1, 2)
    try:
        out[:] = -np.linalg.solve(jt, tau_leg[..., None])[..., 0]
    except np.linalg.LinAlgError:
        for i in range(len(tau_leg)):
            if abs(np.linalg.det(jt[i])) > _NEAR_SINGULAR:
                out[i] = -np.linalg.solve(jt[i], tau_leg[i])
    return out


class ContactDetector:
    """Hysteresis on the vertical foot force; starts with every foot standing."""

    def __init__(self, config: ContactConfig, n_feet: int) -> None:
        self.config = config
        self.contact = np.ones(n_feet, dtype=bool)

    def reset(self) -> None:
        self.contact = np.ones(len(self.contact), dtype=bool)

    def update(self, vertical_force_n: np.ndarray) -> np.ndarray:
        """New contact flags from (n_feet,) vertical forces; a NaN force keeps the last flag."""
        on, off = self.config.on_force_n, self.config.off_force_n
        # a new array every update: estimates already handed out keep theirs (built from Python bools, which
        # costs less than numpy's five calls on four values)
        self.contact = np.array([(c or f > on) and not f < off
                                 for c, f in zip(self.contact.tolist(), vertical_force_n.tolist(), strict=True)],
                                dtype=bool)
        return self.contact
