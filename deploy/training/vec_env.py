"""`sim_bridge.batch_env.BatchEnv` as an `rsl_rl.env.VecEnv`: numpy in the environment, torch at the seam.

Observations are one group, "policy" (legged_gym's 48 values), read by both actor and critic. The step's
scaled reward terms are kept on `last_terms` for the trainer's log rather than handed to rsl_rl's own
logger, which the trainer does not use.
"""

from __future__ import annotations

import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from sim_bridge.batch_env import BatchEnv


class RslVecEnv(VecEnv):
    def __init__(self, env: BatchEnv, cfg: dict) -> None:
        self.env = env
        self.num_envs = env.num_envs
        self.num_actions = env.num_actions
        self.max_episode_length = env.max_episode_length
        self.device = "cpu"
        self.cfg = cfg
        self.last_terms: dict[str, np.ndarray] = {}
        self._obs = self._wrap(env.reset())

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return torch.from_numpy(self.env.episode_length)

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        self.env.episode_length[:] = np.asarray(value, dtype=np.int64)

    def _wrap(self, obs: np.ndarray) -> TensorDict:
        return TensorDict({"policy": torch.from_numpy(obs)}, batch_size=[self.num_envs])

    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        obs, rewards, dones, info = self.env.step(actions.detach().cpu().numpy())
        self._obs = self._wrap(obs)
        self.last_terms = info["terms"]
        extras = {"time_outs": torch.from_numpy(info["time_outs"])}
        return self._obs, torch.from_numpy(rewards.astype(np.float32)), torch.from_numpy(dones), extras
