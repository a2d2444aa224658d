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

from estimator import kernels


@dataclass(frozen=True, slots=True)
class ContactConfig:
    on_force_n: float     # vertical foot force above which a foot in swing counts as standing
    off_force_n: float    # below which a standing foot counts as lifted (<= on_force_n)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.on_force_n) and math.isfinite(self.off_force_n)
                and 0 <= self.off_force_n <= self.on_force_n):
            raise ValueError(f"contact: expected 0 <= off_force_n <= on_force_n, got off {self.off_force_n}, "
                             f"on {self.on_force_n}")


def foot_forces(jacobian: np.ndarray, tau_leg: np.ndarray) -> np.ndarray:
    """(n_feet, 3) ground force on each foot in the base frame from (n_feet, 3, 3) J and (n_feet, 3) tau.

    A leg near singular (fully stretched, |det J| <= 1e-9 m^3/rad^3) has no defined force: its row is NaN.
    """
    out = np.empty(tau_leg.shape)
    kernels.foot_forces(np.asarray(jacobian, dtype=float), np.asarray(tau_leg, dtype=float), out)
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
        # a new array every update: estimates already handed out keep theirs
        out = np.empty(len(self.contact), dtype=bool)
        kernels.hysteresis(self.contact, np.asarray(vertical_force_n, dtype=float), self.config.on_force_n,
                           self.config.off_force_n, out)
        self.contact = out
        return out
