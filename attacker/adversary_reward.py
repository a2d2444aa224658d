"""The adversary's reward (Shi et al., eq. 2): −1 per alive step plus auxiliary terms that guide exploration.

r = alive·1[alive] + orient·g_z + shake·(ωx² + ωy²) + torque·Σ_j ReLU(|τ_j|/τ_lim,j − 1)

with g_z the z of gravity projected into the base frame (−1 upright, 0 on its side), ω the base angular
velocity in the base frame. The paper's weights: alive −1, orient 0.1, shake 0.05, torque 5.0; per
policy step, no dt. `zero_sum` replaces it all by minus the locomotion policy's own reward (the ablation).
Pure numpy over a batch of environments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class AdversaryReward:
    alive: float = -1.0       # per step the robot has not fallen
    orient: float = 0.1       # × projected gravity z
    shake: float = 0.05       # × (ωx² + ωy²), rad²/s²
    torque: float = 5.0       # × Σ ReLU(|τ| / τ_lim − 1)
    zero_sum: bool = False    # the ablation: minus the policy's reward, nothing else

    def terms(self, *, alive: np.ndarray, projected_gravity_z: np.ndarray, ang_vel_body: np.ndarray,
              torques: np.ndarray, torque_limits: np.ndarray, policy_reward: np.ndarray) -> dict[str, np.ndarray]:
        """Each weighted term, (n,) per environment; their sum is the reward."""
        if self.zero_sum:
            return {"zero_sum": -policy_reward}
        over = np.maximum(np.abs(torques) / torque_limits - 1.0, 0.0).sum(axis=1)
        return {"alive": self.alive * alive.astype(np.float64), "orient": self.orient * projected_gravity_z,
                "shake": self.shake * (ang_vel_body[:, 0] ** 2 + ang_vel_body[:, 1] ** 2), "torque": self.torque * over}
