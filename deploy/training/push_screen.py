"""The daemon's push suite (`eval-policy --suite push`, the paper's ST1 and ST2) run in the batch environment:
thousands of trials at once, to rank policies or a finetune's checkpoints before the daemon's trials judge them.

The same physics, PD law and fall rule as the daemon (trunk contact or tilt beyond the robot's fall_tilt_deg),
on the robot's nominal model: no friction or mass randomisation, no training pushes, no observation noise (the
daemon's trials read ground truth). Each trial starts at the default pose at rest, walks `settle_s` with one
command drawn in the paper's command space, then holds one random horizontal force on the base ("constant") or a
new one every `period_s` ("periodic") for `duration_s`; magnitudes U(0, max_push_force_n), headings U(-pi, pi),
as `deploy.policy_eval.push_forces` draws them. A fall at any time counts, as in the daemon.

What differs from the daemon's trials: no stand ramp (the settle starts from the pose instead), no IMU noise, and
the forces of one trial are not those of the daemon's trial of the same index. Measured on ANYmal C's finetunes
(docs/training.md), the screen ranks policies as the daemon's trials do, at about 1/10 of the time per trial.

`screen_tracking` runs eval-policy's tracking grid the same way, and `screen_walk` its 60 s walk at 0.4 m/s: the
RMSE and the mean speed are the daemon's to within 0.001 m/s, so a finetune can stop at issue 3's whole bar.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bus.errors import ConfigError, ContractError
from deploy.training.config import TrainConfig
from sim_bridge.batch_env import BatchEnv, TaskConfig

Policy = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True, slots=True)
class PushScreen:
    """How many trials, at which seed, and their timing (the daemon's suite: 10 s trials, 0.5 Hz, ±0.5 commands)."""

    trials: int = 1024              # in all: half constant, half periodic
    seed: int = 1000                # a seed no daemon evaluation uses, so choosing on it chooses on none of theirs
    settle_s: float = 3.0           # walking before the first push (the daemon: a stand ramp, then 2 s)
    duration_s: float = 10.0
    period_s: float = 2.0
    command_max: tuple[float, float, float] = (0.5, 0.5, 0.5)
    force_scale: float = 1.0        # x the robot's max_push_force_n

    def __post_init__(self) -> None:
        checks = {"trials": self.trials >= 2 and self.trials % 2 == 0, "settle_s": self.settle_s >= 0,
                  "duration_s": self.duration_s > 0, "period_s": self.period_s > 0,
                  "command_max": all(c >= 0 for c in self.command_max), "force_scale": self.force_scale >= 0}
        if bad := [k for k, ok in checks.items() if not ok]:
            raise ValueError(f"push screen: out of range: {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)} "
                             "(trials: an even number >= 2, half of each kind; times > 0)")


def screen_task(task: TaskConfig, num_envs: int, fall_tilt_deg: float) -> TaskConfig:
    """The training task as the daemon's trials run it: nominal robot, no pushes or noise of its own, commands
    held, the daemon's fall rule, and a reset to the default pose at rest."""
    return dataclasses.replace(
        task, num_envs=num_envs, noise=dataclasses.replace(task.noise, enabled=False), randomize_friction=False,
        randomize_base_mass=False, push_robots=False, max_push_force_n=0.0, reset_base_vel=0.0,
        reset_joint_scale=(1.0, 1.0), resampling_time_s=1e6, episode_length_s=1e6, fall_tilt_deg=fall_tilt_deg)


def _nominal_env(cfg: TrainConfig, commands: np.ndarray, seed: int, nthread: int) -> tuple[BatchEnv, np.ndarray]:
    """A robot per row of `commands` (n, 3), on `screen_task`, at the default pose holding its command; with the
    first observation."""
    r = cfg.robot
    env = BatchEnv(r.model, r.joint_names, r.default_joint_angles,
                   screen_task(cfg.task, len(commands), r.fall_tilt_deg), seed=seed, nthread=nthread)
    env.reset()
    env.commands[:] = commands
    return env, env.compute_observations()


def _held_velocities(cfg: TrainConfig, policy: Policy, commands: np.ndarray, settle_s: float, duration_s: float,
                     nthread: int) -> tuple[np.ndarray, np.ndarray]:
    """Each robot walks its command for `settle_s` + `duration_s`: the base-frame (vx, vy, yaw rate) of every
    policy step after `settle_s`, (steps, n, 3), and which robots fell at any time, (n,)."""
    env, obs = _nominal_env(cfg, commands, seed=0, nthread=nthread)
    settle, steps = round(settle_s / env.dt), round(duration_s / env.dt)
    velocities, fell = np.zeros((steps, len(commands), 3)), np.zeros(len(commands), dtype=bool)
    with torch.inference_mode():
        for i in range(settle + steps):
            obs, _, _, _ = env.step(policy(torch.from_numpy(obs)).numpy())
            fell |= env.fell
            if i >= settle:
                lin_b, ang_b = env.base_velocities()
                velocities[i - settle] = np.column_stack([lin_b[:, :2], ang_b[:, 2]])
    return velocities, fell


def screen_pushes(cfg: TrainConfig, policy: Policy, screen: PushScreen = PushScreen()) -> dict[str, int]:
    """Falls of `policy` (raw observations in, actions out: an export or `load_actor`'s) in each kind of trial.

    Returns {"constant": falls, "periodic": falls, "trials_per_kind": n}.
    """
    r, n = cfg.robot, screen.trials
    rng = np.random.default_rng(screen.seed)
    periodic = np.arange(n) >= n // 2
    env, obs = _nominal_env(cfg, rng.uniform(-1.0, 1.0, (n, 3)) * np.array(screen.command_max), seed=screen.seed,
                            nthread=cfg.num_threads)
    count = math.ceil(screen.duration_s / screen.period_s)
    heading = rng.uniform(-math.pi, math.pi, (n, count))
    magnitude = rng.uniform(0.0, screen.force_scale * r.max_push_force_n, (n, count))
    forces = np.stack([np.cos(heading) * magnitude, np.sin(heading) * magnitude, np.zeros((n, count))], axis=2)
    forces[~periodic] = forces[~periodic, :1]   # constant: the first force for the whole trial
    settle, steps = round(screen.settle_s / env.dt), round(screen.duration_s / env.dt)
    per = round(screen.period_s / env.dt)
    fallen = np.zeros(n, dtype=bool)
    with torch.inference_mode():
        for i in range(settle + steps):
            if i >= settle:   # a fallen robot is reset by the env and walks on unpushed; it counts no more
                env.attack_base_force[:] = np.where(fallen[:, None], 0.0, forces[:, (i - settle) // per])
            actions = policy(torch.from_numpy(obs)).numpy()
            obs, _, _, _ = env.step(actions)
            fallen |= env.fell
    return {"constant": int(fallen[~periodic].sum()), "periodic": int(fallen[periodic].sum()),
            "trials_per_kind": n // 2}


def screen_tracking(cfg: TrainConfig, policy: Policy, ranges: dict[str, tuple[float, float]], settle_s: float = 3.0,
                    duration_s: float = 5.0) -> dict[str, float]:
    """`eval-policy`'s tracking suite in the batch environment: its 45-command grid over `ranges` (the policy's
    deployed command ranges), all at once on the nominal robot; RMSE of the base-frame (vx, vy) and yaw rate
    against each command over the `duration_s` after `settle_s`, as the daemon's suite computes it.

    Returns {"rmse_lin": m/s, "rmse_yaw": rad/s, "falls": n, "commands": 45}.
    """
    from deploy.policy_eval import command_grid

    grid = np.array(command_grid(ranges))
    velocities, fell = _held_velocities(cfg, policy, grid, settle_s, duration_s, cfg.num_threads)
    err = velocities - grid
    return {"rmse_lin": float(np.sqrt(np.mean(np.sum(err[..., :2] ** 2, axis=-1)))),
            "rmse_yaw": float(np.sqrt(np.mean(err[..., 2] ** 2))), "falls": int(fell.sum()), "commands": len(grid)}


def screen_walk(cfg: TrainConfig, policy: Policy, settle_s: float = 3.0) -> dict[str, Any]:
    """`eval-policy`'s walk suite in the batch environment: one robot on the nominal model, its walk command
    (0.4 m/s forward) for its 60 s after `settle_s`; mean base-frame (vx, vy, yaw rate) over those 60 s.

    Returns {"command", "duration_s", "mean_velocity", "speed_error" (m/s, forward), "fell"}.
    """
    from deploy.policy_eval import EvalSettings

    d = EvalSettings()
    velocities, fell = _held_velocities(cfg, policy, np.array([d.walk_command]), settle_s, d.walk_duration_s,
                                        nthread=1)
    mean = velocities[:, 0].mean(axis=0)
    return {"command": list(d.walk_command), "duration_s": d.walk_duration_s, "mean_velocity": mean.tolist(),
            "speed_error": float(abs(mean[0] - d.walk_command[0])), "fell": bool(fell[0])}


def checkpoint_number(path: Path) -> int:
    """N of an rsl_rl `model_<N>.pt`."""
    try:
        return int(path.stem.removeprefix("model_"))
    except ValueError:
        raise ConfigError(f"{path}: expected a checkpoint named model_<iteration>.pt") from None


def screen_policy(cfg: TrainConfig, policy: Policy, screen: PushScreen, ranges: dict[str, tuple[float, float]],
                  name: str, log: Callable[[str], None] = print) -> dict[str, Any]:
    """One policy through the push screen, the tracking grid over `ranges` and the walk: its row, logged under
    `name`."""
    t0 = time.perf_counter()
    falls = screen_pushes(cfg, policy, screen)
    tracking, walk = screen_tracking(cfg, policy, ranges), screen_walk(cfg, policy)
    row = {"falls": falls["constant"] + falls["periodic"], **falls, "tracking": tracking, "walk": walk}
    log(f"push screen: {name}: {row['falls']} of {screen.trials} trials fell (constant {falls['constant']}, "
        f"periodic {falls['periodic']}); tracking RMSE {tracking['rmse_lin']:.3f} m/s, {tracking['rmse_yaw']:.3f} "
        f"rad/s over {tracking['commands']} commands ({tracking['falls']} fell); walk at "
        f"{walk['command'][0]:g} m/s: {walk['mean_velocity'][0]:.3f} m/s{' (fell)' if walk['fell'] else ''}, "
        f"{time.perf_counter() - t0:.0f} s")
    return row


def screen_checkpoints(cfg: TrainConfig, checkpoints: Sequence[Path], screen: PushScreen,
                       ranges: dict[str, tuple[float, float]], log: Callable[[str], None] = print
                       ) -> list[dict[str, Any]]:
    """Each checkpoint's deterministic actor through `screen_policy` (the same trials for each); a row each."""
    from deploy.training.trainer import load_actor

    actors = [load_actor(cfg, path) for path in checkpoints]   # every one refused or loaded before the first screen
    return [{"checkpoint": path.name, **screen_policy(cfg, actor, screen, ranges, path.name, log)}
            for path, actor in zip(checkpoints, actors, strict=True)]


def load_screen_policy(cfg: TrainConfig, contract_path: Path) -> tuple[Policy, dict[str, tuple[float, float]]]:
    """An export's TorchScript network and its contract's command ranges, refused if the contract is not a
    feed-forward policy on the batch env's observation or its gains or action scale are not `cfg`'s task's
    (the screen runs the task's PD)."""
    from deploy.contract import load_contract

    t, r = cfg.task, cfg.robot
    c = load_contract(contract_path, r.joint_names, t.decimation * r.model.physics_dt_s)
    if c.format != "torchscript" or c.recurrent or c.obs_dim != BatchEnv.num_obs:
        raise ContractError(f"{contract_path}: expected a TorchScript, feed-forward policy on the batch env's "
                            f"{BatchEnv.num_obs}-value observation; got {c.format}, recurrent={c.recurrent}, "
                            f"obs_dim {c.obs_dim}")
    if not (np.allclose(c.kp, t.kp) and np.allclose(c.kd, t.kd) and np.isclose(c.action_scale, t.action_scale)):
        raise ContractError(f"{contract_path}: kp {c.kp.tolist()}, kd {c.kd.tolist()}, action_scale {c.action_scale} "
                            f"are not {cfg.path.name}'s task (kp {t.kp}, kd {t.kd}, action_scale {t.action_scale})")
    from deploy.policy import verified_torchscript

    return verified_torchscript(c, r.joint_names), dict(c.command_ranges)
