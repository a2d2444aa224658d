"""The adversary's training environment: many robots walking with a fixed exported policy, under attack.

Each environment step is one adversary decision (one policy tick at the policy's rate, or several at a
lower `rate_hz`, the proposal held). Per tick, as the daemon does: the adversary's output in [-1, 1] × the
envelope's limit is the proposal; `attacker.envelope.bound_step` clamps it to the range and rate-limits the
applied attack; the applied attack offsets the commands and the orientation the policy observes and pushes
the base and feet; the policy (TorchScript, the deployed file) acts; physics steps. An episode ends at a
fall (trunk contact, or tilt beyond the robot file's fall angle, as the daemon's run statistics count it)
or at the time limit. Commands are drawn per episode from the task's ranges (the campaign's ±0.5).

Exposed to rsl_rl as a `VecEnv` with one observation group, "adversary".
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from deploy.training.adversary_config import AdversaryTrainConfig
from deploy.training.attack_batch import BatchAttack
from sim_bridge.batch_env import BatchEnv, TaskConfig


def load_frozen_policy(cfg: AdversaryTrainConfig) -> torch.jit.ScriptModule:
    """The attacked policy, checked as the daemon checks it; the environment runs its contract's joint order."""
    from deploy.policy import verified_torchscript

    return verified_torchscript(cfg.policy_contract, cfg.policy_contract.joint_names)


class AdversaryEnv(VecEnv):
    def __init__(self, cfg: AdversaryTrainConfig, num_envs: int | None = None, seed: int | None = None) -> None:
        task = cfg.task if num_envs is None else _with_envs(cfg, num_envs)
        c, r = cfg.policy_contract, cfg.robot
        defaults = dict(zip(c.joint_names, c.default_joint_angles.tolist(), strict=True))
        self.env = env = BatchEnv(r.model, c.joint_names, defaults, task, seed=cfg.seed if seed is None else seed,
                                  nthread=cfg.num_threads)
        env.command_low = np.array([c.command_ranges[k][0] for k in ("lin_vel_x", "lin_vel_y", "ang_vel_z")])
        env.command_high = np.array([c.command_ranges[k][1] for k in ("lin_vel_x", "lin_vel_y", "ang_vel_z")])
        self.cfg = cfg
        self.policy = load_frozen_policy(cfg)
        self.num_envs = n = env.num_envs
        self.num_actions = len(cfg.adversary.outputs)
        self.decision_steps = cfg.decision_steps
        self.max_episode_length = math.ceil(env.max_episode_length / self.decision_steps)
        self.device = "cpu"
        self.dt = env.dt * self.decision_steps
        self.attack = BatchAttack(env, envelope=cfg.envelope, outputs=cfg.adversary.outputs,
                                  output_index=cfg.output_index, terms=cfg.terms, obs_clip=cfg.obs_clip,
                                  output_range=cfg.adversary.output_range)
        self.index, self.limit = self.attack.index, self.attack.limit
        self._out_limit = self.limit[self.index]
        self.last_delta = 0.0
        self.record: list[tuple[np.ndarray, np.ndarray]] | None = None   # a list: every tick's applied outputs
        self.episode_length = np.zeros(n, dtype=np.int64)
        self.last_terms: dict[str, np.ndarray] = {}
        self.last_fell = np.zeros(n, dtype=bool)
        self.last_length = np.zeros(n, dtype=np.int64)   # decisions each episode had lasted, at the last step
        self._torque_limits = env._effort
        env.reset()
        self._obs = self._observe()

    # rsl_rl reads and writes the episode counters to stagger the first episodes
    @property
    def episode_length_buf(self) -> torch.Tensor:
        return torch.from_numpy(self.episode_length)

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        self.episode_length[:] = np.asarray(value, dtype=np.int64)
        self.env.episode_length[:] = self.episode_length * self.decision_steps

    def get_observations(self) -> TensorDict:
        return self._obs

    def _observe(self) -> TensorDict:
        return TensorDict({"adversary": torch.from_numpy(self.attack.observe())}, batch_size=[self.num_envs])

    @property
    def applied(self) -> np.ndarray:
        return self.attack.applied

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        out = np.clip(actions.detach().cpu().numpy().astype(np.float64), -1.0, 1.0)
        proposal = self.attack.proposal(out)
        n = self.num_envs
        reward, dones, time_outs, fell = np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
        terms: dict[str, np.ndarray] = {}
        delta_sum, delta_n = 0.0, 0
        for _ in range(self.decision_steps):
            before = self.attack.applied[:, self.index]
            self.attack.tick(np.where(dones[:, None], 0.0, proposal))
            change = np.abs(self.attack.applied[:, self.index] - before)[~dones] / np.maximum(self._out_limit, 1e-12)
            if self.record is not None:
                self.record.append((self.attack.applied[:, self.index].copy(), ~dones))
            delta_sum, delta_n = delta_sum + change.sum(), delta_n + change.size
            with torch.inference_mode():
                policy_obs = torch.from_numpy(self.env.compute_observations())
                policy_actions = self.policy(policy_obs).numpy()
            _, policy_reward, done, info = self.env.step(policy_actions)
            s = self.env.step_inputs
            live = ~dones   # an environment already done in this decision has started its next episode
            step_terms = self.cfg.reward.terms(
                alive=~self.env.fell, projected_gravity_z=s.projected_gravity[:, 2], ang_vel_body=s.ang_vel_b,
                torques=s.torques, torque_limits=self._torque_limits, policy_reward=policy_reward)
            for k, v in step_terms.items():
                terms[k] = terms.get(k, 0.0) + np.where(live, v, 0.0)
                reward += np.where(live, v, 0.0)
            fell |= live & self.env.fell
            time_outs |= live & info["time_outs"]
            dones |= done
            self.attack.applied[done] = 0.0   # the environment reset; its attack starts again from zero
        self.episode_length += 1
        self.attack.last_output = np.where(dones[:, None], 0.0, out)
        self.last_fell = fell
        self.last_length = self.episode_length.copy()
        self.episode_length[dones] = 0
        self.last_terms = terms
        # mean |change of the applied attack| per tick, as a fraction of each output's range (smoothness)
        self.last_delta = delta_sum / delta_n if delta_n else 0.0
        self._obs = self._observe()
        extras = {"time_outs": torch.from_numpy(time_outs)}
        return self._obs, torch.from_numpy(reward.astype(np.float32)), torch.from_numpy(dones), extras


def _with_envs(cfg: AdversaryTrainConfig, num_envs: int) -> TaskConfig:
    return dataclasses.replace(cfg.task, num_envs=num_envs)
