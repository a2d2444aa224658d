"""Left-right symmetry for PPO (rsl_rl's `Symmetry` extension): mirror legged_gym's 48 observations and the actions.

A robot mirrored across its sagittal plane is the same robot: a policy should answer a mirrored state with the
mirrored action. rsl_rl appends the mirrored samples to every mini-batch (`use_data_augmentation`) and/or penalises
the policy's disagreement with its own mirror image (`use_mirror_loss`); both call `augment` with the environment,
which carries the robot's `JointMirror` as `mirror`. Each side then learns from the other's experience (in
ANYmal C's push finetune that spread a leftward weakness to the right instead of curing it: docs/training.md).

Mirroring maps y to -y: velocities along the forward and vertical axes and the forward component of gravity keep
their sign, the lateral ones change it; angular velocity, a pseudo-vector, keeps its lateral component and changes
the other two; the command's lateral speed and yaw rate change sign. Joint terms swap with their counterparts and
the robot file's `negated` joints change sign (deploy.config.MirrorConfig).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict

from bus.errors import ConfigError
from deploy.config import RobotConfig

OBS_GROUP = "policy"
NUM_OBS = 48
# Signs of the 12 base terms: lin_vel (x, y, z), ang_vel (x, y, z), projected gravity (x, y, z), command (x, y, yaw).
_BASE_SIGNS = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0)


@dataclass(frozen=True, slots=True)
class JointMirror:
    """The mirror as index and sign arrays over the policy's joint order; a mirrored vector is v[index] * sign."""

    joint_index: torch.Tensor  # (12,) int: position of each joint's counterpart
    joint_sign: torch.Tensor   # (12,) float: -1 for the negated joints
    obs_index: torch.Tensor    # (48,) int
    obs_sign: torch.Tensor     # (48,) float

    @classmethod
    def of(cls, robot: RobotConfig) -> JointMirror:
        if robot.mirror is None:
            raise ConfigError(f"robot {robot.name!r} has no [mirror] section: symmetric training needs each joint's "
                              "left-right counterpart and the joints negated in the mirror (docs/training.md)")
        names = list(robot.joint_names)
        n = len(names)
        index = torch.tensor([names.index(robot.mirror.counterpart[j]) for j in names])
        # The counterpart's value, with the sign of the joint it lands on (negated sets are closed under swap).
        sign = torch.tensor([-1.0 if j in robot.mirror.negated else 1.0 for j in names])
        obs_index = torch.cat([torch.arange(12)] + [12 + k * n + index for k in range(3)])
        obs_sign = torch.cat([torch.tensor(_BASE_SIGNS), sign, sign, sign])
        if len(obs_index) != NUM_OBS:
            raise ConfigError(f"robot {robot.name!r}: symmetry expects legged_gym's {NUM_OBS} observations "
                              f"(12 joints), got {n} joints")
        return cls(joint_index=index, joint_sign=sign, obs_index=obs_index, obs_sign=obs_sign)

    def observations(self, obs: torch.Tensor) -> torch.Tensor:
        return obs[..., self.obs_index] * self.obs_sign.to(obs.dtype)

    def actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions[..., self.joint_index] * self.joint_sign.to(actions.dtype)


def augment(env: Any, obs: TensorDict | None = None, actions: torch.Tensor | None = None
            ) -> tuple[TensorDict | None, torch.Tensor | None]:
    """rsl_rl's `data_augmentation_func`: each batch followed by its mirror image (twice the rows)."""
    mirror: JointMirror = env.mirror
    obs_out = None
    if obs is not None:
        o = obs[OBS_GROUP]
        both = torch.cat([o, mirror.observations(o)])
        obs_out = TensorDict({OBS_GROUP: both}, batch_size=[both.shape[0]])
    actions_out = None if actions is None else torch.cat([actions, mirror.actions(actions)])
    return obs_out, actions_out
