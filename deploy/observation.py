"""The policy's observation, built every tick from the estimate exactly as its contract says.

Everything that depends only on the contract (term slices, scales, the robot-to-policy joint
permutation, the history layout) is worked out once in the constructor, so `build` is a handful
of preallocated array operations: it runs every tick, up to 1.5 kHz in lockstep runs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bus.errors import ContractError
from bus.quaternion import gravity_in_base
from deploy.contract import PolicyContract

# Term name -> position in the tuple of sources `build` assembles each tick.
_SOURCES = ("base_lin_vel", "base_ang_vel", "projected_gravity", "commands", "dof_pos", "dof_vel", "actions")


class ObservationBuilder:
    """Turns one tick's state into the policy input and the policy's action into joint targets.

    Inputs to `build` are in the robot's joint order; the policy's order comes from the contract
    and is applied through a permutation computed here, never by assuming the two agree.
    """

    def __init__(self, contract: PolicyContract, robot_joint_names: Sequence[str]) -> None:
        robot = list(robot_joint_names)
        missing = [n for n in contract.joint_names if n not in robot]
        if missing or len(robot) != contract.num_actions:
            raise ContractError(
                f"{contract.path} [policy] joint_names: expected the robot's joints {robot}, "
                f"got {list(contract.joint_names)}"
            )
        self.contract = contract
        n = contract.num_actions
        # q_policy = q_robot[perm]; q_robot[perm] = x_policy, i.e. x_robot = x_policy[inverse].
        self._perm = np.array([robot.index(name) for name in contract.joint_names], dtype=np.intp)
        self._inverse = np.argsort(self._perm)
        self._default = contract.default_joint_angles.copy()
        self._action_scale = contract.action_scale
        self._action_clip = contract.action_clip
        self._last_action = np.zeros(n)

        frame = contract.frame_size
        self._plan: list[tuple[int, int, int]] = []
        start = 0
        for term in contract.terms:
            self._plan.append((_SOURCES.index(term.name), start, start + term.size))
            start += term.size
        self._scale = np.concatenate([t.scale for t in contract.terms])
        self._clip = contract.obs_clip
        self._frame = np.empty(frame)
        self._history = np.zeros((contract.history_length, frame), dtype=np.float32)
        self._flat_history = self._history.reshape(-1)
        self._fresh = True
        # Term-major output interleaves the history: each term's frames, oldest first, then the next term.
        self._gather: np.ndarray | None = None
        if contract.history_length > 1 and contract.history_layout == "term_major":
            rows = np.arange(contract.history_length)[:, None] * frame
            self._gather = np.concatenate([(rows + np.arange(a, b)).reshape(-1) for _, a, b in self._plan])
        self._nq = (n,)

    def reset(self) -> None:
        """Forget the history and the last action; the next frame fills the whole history."""
        self._fresh = True
        self._last_action[:] = 0.0

    def build(
        self,
        *,
        base_lin_vel_body: np.ndarray,
        base_ang_vel_body: np.ndarray,
        base_quat_wxyz: np.ndarray,
        command_vxvywz: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
    ) -> np.ndarray:
        """The (obs_dim,) float32 policy input: terms scaled, clipped to ±clip, history stacked.

        Velocities in the base frame (m/s, rad/s), the command as (vx m/s, vy m/s, wz rad/s),
        q (rad) and dq (rad/s) in the robot's joint order. Non-finite inputs stay non-finite.
        Returns a new array, so a caller may offset it (an observation attack) or keep it (the log)
        without touching the history.
        """
        if q.shape != self._nq or dq.shape != self._nq:
            raise ValueError(f"q and dq: expected shape {self._nq} (robot joint order), got {q.shape} and {dq.shape}")
        w, x, y, z = base_quat_wxyz.tolist() if isinstance(base_quat_wxyz, np.ndarray) else base_quat_wxyz
        sources = (
            base_lin_vel_body,
            base_ang_vel_body,
            gravity_in_base(w, x, y, z),
            command_vxvywz,
            q[self._perm] - self._default,
            dq[self._perm],
            self._last_action,
        )
        frame = self._frame
        for src, a, b in self._plan:
            frame[a:b] = sources[src]
        np.multiply(frame, self._scale, out=frame)
        # minimum/maximum instead of np.clip: cheaper per call, and NaN still propagates.
        np.minimum(frame, self._clip, out=frame)
        np.maximum(frame, -self._clip, out=frame)

        history = self._history
        if self._fresh:
            history[:] = frame  # Isaac Lab's convention: a fresh buffer is filled with its first frame
            self._fresh = False
        elif len(history) > 1:
            history[:-1] = history[1:]
            history[-1] = frame
        else:
            history[0] = frame
        if self._gather is not None:
            return self._flat_history.take(self._gather)
        return self._flat_history.copy()

    def record_action(self, action: np.ndarray) -> None:
        """Remember the action just sent (policy order) for the `actions` term, clipped as applied."""
        np.clip(action, -self._action_clip, self._action_clip, out=self._last_action)

    def joint_targets(self, action: np.ndarray) -> np.ndarray:
        """Joint position targets (rad) in the robot's order: default + action_scale * clip(action)."""
        clipped = np.clip(action, -self._action_clip, self._action_clip)
        return (self._default + self._action_scale * clipped)[self._inverse]

    def to_robot_order(self, per_joint_policy: np.ndarray) -> np.ndarray:
        """A per-joint array in the policy's order (e.g. the contract's kp, kd) in the robot's order."""
        return np.asarray(per_joint_policy)[self._inverse]
