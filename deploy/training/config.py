"""Training config files (`configs/train/*.toml`): the task, the networks and every PPO value, explicit.

rsl_rl's constructors have defaults of their own that differ from legged_gym's; here every algorithm
and network value is a required key, so a config file says everything its run used. Paths are
relative to the file. The push bound is the robot file's (`max_push_force_n`), never the train file's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from bus.errors import ConfigError
from bus.records import build, load_toml, to_builtin
from deploy.config import RobotConfig, load_robot_config
from sim_bridge.batch_env import TaskConfig

# [task] keys with no default that fits every robot: one left out would train the robot on another robot's PD.
_ROBOT_TASK_KEYS = ("kp", "kd", "action_scale")


@dataclass(frozen=True, slots=True)
class DistributionSection:
    class_name: Literal["GaussianDistribution"]
    init_std: float
    std_type: Literal["scalar", "log"]


_Activation = Literal["elu", "relu", "tanh", "selu", "lrelu", "sigmoid", "softplus", "gelu", "swish", "mish"]


@dataclass(frozen=True, slots=True)
class CriticSection:
    """rsl_rl.models.MLPModel's arguments, by their names there."""

    class_name: Literal["MLPModel"]
    hidden_dims: tuple[int, ...]
    activation: _Activation
    obs_normalization: bool

    def __post_init__(self) -> None:
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError(f"hidden_dims: expected one or more positive widths, got {list(self.hidden_dims)}")


@dataclass(frozen=True, slots=True)
class ActorSection(CriticSection):
    """The critic's arguments plus the output distribution."""

    distribution_cfg: DistributionSection


@dataclass(frozen=True, slots=True)
class AlgorithmSection:
    """rsl_rl.algorithms.PPO's arguments, by their names there."""

    class_name: Literal["PPO"]
    num_learning_epochs: int
    num_mini_batches: int
    clip_param: float
    gamma: float
    lam: float
    value_loss_coef: float
    entropy_coef: float
    learning_rate: float
    max_grad_norm: float
    optimizer: Literal["adam", "adamw", "sgd", "rmsprop"]
    use_clipped_value_loss: bool
    schedule: Literal["adaptive", "fixed"]
    desired_kl: float
    normalize_advantage_per_mini_batch: bool

    def __post_init__(self) -> None:
        checks = {"num_learning_epochs": self.num_learning_epochs >= 1, "num_mini_batches": self.num_mini_batches >= 1,
                  "clip_param": self.clip_param > 0, "gamma": 0 < self.gamma <= 1, "lam": 0 <= self.lam <= 1,
                  "learning_rate": self.learning_rate > 0, "max_grad_norm": self.max_grad_norm > 0,
                  "desired_kl": self.desired_kl > 0}
        if bad := [k for k, ok in checks.items() if not ok]:
            raise ValueError(f"out of range: {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}")


@dataclass(frozen=True, slots=True)
class RunnerSection:
    num_steps_per_env: int      # policy steps per environment per iteration
    max_iterations: int
    save_interval: int          # a checkpoint every this many iterations (and at the end)
    init_at_random_ep_len: bool  # legged_gym: stagger the first episodes so resets spread out
    log_interval: int = 10      # a console line every this many iterations (every one goes to the log file)

    def __post_init__(self) -> None:
        if min(self.num_steps_per_env, self.max_iterations, self.save_interval, self.log_interval) < 1:
            raise ValueError(f"expected num_steps_per_env, max_iterations, save_interval, log_interval >= 1: {self}")


@dataclass(frozen=True, slots=True)
class SymmetrySection:
    """rsl_rl's Symmetry extension (deploy/training/symmetry.py), by its argument names; needs the robot's [mirror]."""

    use_data_augmentation: bool = True  # every mini-batch also holds its mirror image
    use_mirror_loss: bool = False       # penalise the policy's disagreement with its mirror image
    mirror_loss_coeff: float = 0.0

    def __post_init__(self) -> None:
        if not (self.use_data_augmentation or self.use_mirror_loss):
            raise ValueError("expected use_data_augmentation or use_mirror_loss true; leave [symmetry] out for neither")
        if not self.mirror_loss_coeff >= 0:
            raise ValueError(f"mirror_loss_coeff: expected >= 0, got {self.mirror_loss_coeff}")


@dataclass(frozen=True, slots=True)
class _TrainFile:
    name: str
    robot: str
    seed: int
    run_dir: str
    export_dir: str
    task: TaskConfig
    runner: RunnerSection
    actor: ActorSection
    critic: CriticSection
    algorithm: AlgorithmSection
    num_threads: int = 2  # physics threads and torch threads (they never run at once)
    symmetry: SymmetrySection | None = None  # None: no left-right symmetry

    def __post_init__(self) -> None:
        check_run_file(self.seed, self.num_threads)


MAX_THREADS = 256


def check_envelope_scale(robot: RobotConfig, scale: float, where: str) -> None:
    """The robot's [attack] envelope x `scale` within its field limits: refused before training, not by a
    ValueError about a range the file never set (`orientation_max_deg` for a base-force adversary)."""
    try:
        robot.attack.scaled(scale)
    except ValueError as exc:
        raise ConfigError(f"{where} envelope_scale = {scale:g}: the robot's [attack] envelope x {scale:g} is past "
                          f"its limits ({exc})") from None


def check_run_file(seed: int, num_threads: int | None = None) -> None:
    """The values every training file has: a seed numpy takes, and threads a machine can have (a million made
    OpenBLAS fail after the robots were built)."""
    if seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed}")
    if num_threads is not None and not 1 <= num_threads <= MAX_THREADS:
        raise ValueError(f"num_threads: expected 1 to {MAX_THREADS}, got {num_threads}")


def check_output_dirs(path: Path, **dirs: Path) -> None:
    """Refuse, before any training, a run or export folder that is an existing file: the export came at the end."""
    for key, folder in dirs.items():
        if folder.exists() and not folder.is_dir():
            raise ConfigError(f"{path} {key}: {folder} is a file; expected a folder (made if missing)")


@dataclass(frozen=True, slots=True)
class TrainConfig:
    path: Path
    name: str
    robot_file: Path
    robot: RobotConfig
    seed: int
    run_dir: Path
    export_dir: Path
    task: TaskConfig
    runner: RunnerSection
    actor: ActorSection
    critic: CriticSection
    algorithm: AlgorithmSection
    num_threads: int
    symmetry: SymmetrySection | None = None

    def rsl_rl_cfg(self) -> dict[str, Any]:
        """The runner config rsl_rl's OnPolicyRunner takes (actor and critic both read the "policy" group)."""
        return {
            "num_steps_per_env": self.runner.num_steps_per_env,
            "save_interval": self.runner.save_interval,
            "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
            "actor": to_builtin(self.actor),
            "critic": to_builtin(self.critic),
            "algorithm": {**to_builtin(self.algorithm), "rnd_cfg": None, "symmetry_cfg": self._symmetry_cfg()},
            "check_for_nan": True,
        }

    def _symmetry_cfg(self) -> dict[str, Any] | None:
        if self.symmetry is None:
            return None
        return {**to_builtin(self.symmetry), "data_augmentation_func": "deploy.training.symmetry:augment"}

    def resolved(self) -> dict[str, Any]:
        """Everything the run used, as plain data (written beside checkpoints and into the card)."""
        return {"name": self.name, "config": str(self.path), "robot": str(self.robot_file), "seed": self.seed,
                "num_threads": self.num_threads, "task": to_builtin(self.task), "runner": to_builtin(self.runner),
                **self.rsl_rl_cfg()}


def load_train_config(path: Path | str, **overrides: Any) -> TrainConfig:
    """Load a training config and its robot file. `overrides` replace top-level values (seed, run_dir,
    export_dir) or runner values (max_iterations), `num_envs` the task's, `task` (a mapping) any task values, and
    `symmetry` (a SymmetrySection) the file's [symmetry], all re-validated."""
    path = Path(path).resolve()
    raw = load_toml(path, "training config")
    if overrides.get("task"):   # a finetune's task values (robustify), over the file's; a sub-table
        task = raw.setdefault("task", {})  # ([task.rewards], [task.noise]) is merged key by key, not replaced
        for key, value in overrides["task"].items():
            both = isinstance(value, dict) and isinstance(task.get(key), dict)
            task[key] = {**task[key], **value} if both else value
    task_raw = raw.get("task")
    if missing := [k for k in _ROBOT_TASK_KEYS if not isinstance(task_raw, dict) or k not in task_raw]:
        raise ConfigError(f"{path} [task]: missing {missing}: the PD gains and action scale are the robot's "
                          "(legged_gym's A1 kp 20, kd 0.5, action_scale 0.25; ANYmal C 80, 2, 0.5), so a training "
                          "config sets them")
    if "max_push_force_n" in raw.get("task", {}):
        raise ConfigError(f"{path} [task] max_push_force_n: the push bound is the robot file's max_push_force_n; "
                          "remove it here")
    raw.setdefault("task", {})["max_push_force_n"] = 0.0  # placeholder, replaced by the robot's bound below
    for key in ("seed", "run_dir", "export_dir"):
        if overrides.get(key) is not None:
            raw[key] = overrides[key] if key == "seed" else str(Path(overrides[key]).resolve())
    if overrides.get("max_iterations") is not None:
        raw.setdefault("runner", {})["max_iterations"] = overrides["max_iterations"]
    if overrides.get("num_envs") is not None:
        raw["task"]["num_envs"] = overrides["num_envs"]
    f = build(_TrainFile, raw, str(path))
    robot_file = (path.parent / f.robot).resolve()
    robot = load_robot_config(robot_file)
    symmetry = overrides.get("symmetry") or f.symmetry
    if symmetry is not None and robot.mirror is None:
        raise ConfigError(f"{path} [symmetry]: the robot file {robot_file} has no [mirror] section (each joint's "
                          "left-right counterpart and the joints negated in the mirror; docs/training.md)")
    try:
        task = dataclasses.replace(f.task, max_push_force_n=robot.max_push_force_n)
    except ValueError as exc:
        raise ConfigError(f"{path} [task]: {exc}") from None
    run_dir, export_dir = (path.parent / f.run_dir).resolve(), (path.parent / f.export_dir).resolve()
    check_output_dirs(path, run_dir=run_dir, export_dir=export_dir)
    return TrainConfig(path=path, name=f.name, robot_file=robot_file, robot=robot, seed=f.seed,
                       run_dir=run_dir, export_dir=export_dir,
                       task=task, runner=f.runner, actor=f.actor, critic=f.critic, algorithm=f.algorithm,
                       num_threads=f.num_threads, symmetry=symmetry)
