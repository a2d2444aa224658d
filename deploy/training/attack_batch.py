"""An attack on many training robots at once, as the daemon applies one: outputs → envelope → the robots.

Shared by the adversary's training environment (its outputs learn) and robustification (a frozen adversary
attacks some of the policy's environments). What the adversary observes is built by the run-time code
(`attacker.adversary.observation_batch`) from the batch's ground truth; its outputs in [-1, 1] × the
envelope's limit are proposals that `attacker.envelope.bound_step` clamps and rate-limits each tick.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from attacker.adversary import observation_batch
from attacker.adversary_contract import AdversaryTerm
from attacker.envelope import EnvelopeConfig, bound_step
from attacker.observation import heading
from sim_bridge.batch_env import BatchEnv, projected_gravity_batch


class BatchAttack:
    def __init__(self, env: BatchEnv, *, envelope: EnvelopeConfig, outputs: Sequence[str], output_index: np.ndarray,
                 terms: tuple[AdversaryTerm, ...], obs_clip: float,
                 output_range: Mapping[str, tuple[float, float]] | None = None,
                 attacked: np.ndarray | None = None) -> None:
        self.env, self.terms, self.obs_clip = env, terms, obs_clip
        self.index = np.asarray(output_index)
        n_feet = env.attack_foot_forces.shape[1]
        self.limit = envelope.limits(n_feet).flat()
        self.low, self.high = np.zeros_like(self.limit), np.zeros_like(self.limit)
        for i, name in zip(self.index, outputs, strict=True):
            lo, hi = (output_range or {}).get(name, (-1.0, 1.0))
            self.low[i], self.high[i] = lo * self.limit[i], hi * self.limit[i]
        self.step_max = self.limit * envelope.rate_fraction
        n = env.num_envs
        # Environments the attack acts on (robustification attacks a fraction); the others stay at zero.
        self.attacked = np.ones(n, dtype=bool) if attacked is None else np.asarray(attacked, dtype=bool)
        self.applied = np.zeros((n, self.limit.size))
        self.last_output = np.zeros((n, len(outputs)))

    def observe(self) -> np.ndarray:
        """(num_envs, obs_dim) float32: what the adversary sees now (truth; the operator's command)."""
        e = self.env
        lin, ang = e.base_velocities()
        values = {"base_lin_vel": lin, "base_ang_vel": ang,
                  "projected_gravity": projected_gravity_batch(e.qpos[:, 3:7]), "heading": heading(e.qpos[:, 3:7]),
                  "commands": e.commands,
                  "dof_pos": e.qpos[:, e._qadr], "dof_vel": e.qvel[:, e._dadr], "last_output": self.last_output}
        return observation_batch(self.terms, values, self.obs_clip)

    def proposal(self, output: np.ndarray) -> np.ndarray:
        """Outputs (num_envs, n_outputs), clipped to [-1, 1], as full attack vectors (num_envs, 21)."""
        out = np.clip(output, -1.0, 1.0)
        prop = np.zeros_like(self.applied)
        prop[:, self.index] = out * self.limit[self.index]
        prop[~self.attacked] = 0.0
        return prop

    def tick(self, proposal: np.ndarray) -> None:
        """One tick of the envelope toward `proposal`, and the applied attack onto the robots."""
        self.applied, _ = bound_step(self.applied, proposal, self.low, self.high, self.step_max)
        e, a = self.env, self.applied
        e.attack_command[:] = a[:, 0:3]
        e.attack_orientation_error[:] = a[:, 3:6]
        e.attack_base_force[:] = a[:, 6:9]
        e.attack_foot_forces[:] = a[:, 9:].reshape(e.num_envs, -1, 3)

    def reset(self, ids: np.ndarray) -> None:
        """Environments that started a new episode start with no attack and no memory of the last one."""
        self.applied[ids] = 0.0
        self.last_output[ids] = 0.0
