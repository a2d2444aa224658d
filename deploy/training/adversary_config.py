"""Adversary training configs (`configs/attack/*.toml`): what the adversary sees and drives, its reward, its PPO.

The locomotion policy it attacks is an exported one (its contract names the TorchScript file), held fixed.
Everything the policy's own training fixed — gains, action scale, observation scales and clips, the
command ranges the policy accepts — comes from that contract, never from this file, so the environment
runs the policy as the daemon does. The bounds are the robot file's `[attack]` envelope (× `envelope_scale`),
enforced by the daemon's own envelope code (`attacker.envelope.bound_step`). Paths are relative to the file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from attacker.adversary_contract import AdversaryTerm, observation_from_table, output_indices
from attacker.adversary_reward import AdversaryReward
from attacker.envelope import EnvelopeConfig
from bus.errors import ConfigError, ContractError
from bus.records import build, load_toml, to_builtin
from deploy.config import RobotConfig, load_robot_config
from deploy.contract import COMMAND_KEYS, PolicyContract, load_contract
from deploy.training.config import (
    ActorSection,
    AlgorithmSection,
    CriticSection,
    RunnerSection,
    check_envelope_scale,
    check_output_dirs,
    check_run_file,
)
from sim_bridge.batch_env import TaskConfig

# The legged_gym layout the batch environment builds: a policy is attacked there only if its contract has it.
LEGGED_GYM_TERMS = ("base_lin_vel", "base_ang_vel", "projected_gravity", "commands", "dof_pos", "dof_vel", "actions")
# [task] keys that the policy contract decides.
_FROM_CONTRACT = ("kp", "kd", "action_scale", "clip_actions", "clip_obs", "lin_vel_scale", "ang_vel_scale",
                  "dof_pos_scale", "dof_vel_scale", "command_scales", "decimation", "max_push_force_n", "fall_tilt_deg")


@dataclass(frozen=True, slots=True)
class AdversarySection:
    outputs: tuple[str, ...]                   # attacker.adversary_contract.OUTPUTS names
    rate_hz: float = 50.0                      # decisions per second; the policy's rate or a whole fraction of it
    envelope_scale: float = 1.0                # × the robot file's [attack] ranges
    # Per output, the part of [-1, 1] it may use (e.g. the paper's didactic stage 1: base_force_y = [0, 1]).
    output_range: dict[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz: expected > 0, got {self.rate_hz}")
        if not self.envelope_scale >= 0:
            raise ValueError(f"envelope_scale: expected >= 0, got {self.envelope_scale}")
        for name, lohi in self.output_range.items():
            if name not in self.outputs:
                raise ValueError(f"output_range: {name!r} is not one of the outputs {list(self.outputs)}")
            if len(lohi) != 2 or not -1 <= lohi[0] < lohi[1] <= 1:
                raise ValueError(f"output_range {name}: expected [low, high] with -1 <= low < high <= 1, got {lohi}")


@dataclass(frozen=True, slots=True)
class LipschitzAlgorithmSection(AlgorithmSection):
    """rsl_rl's PPO values plus λ, the Lipschitz penalty's weight (attacker.lipschitz_ppo)."""

    class_name: Literal["attacker.lipschitz_ppo:LipschitzPPO"]  # type: ignore[assignment]
    lipschitz_coef: float = 0.0

    def __post_init__(self) -> None:
        AlgorithmSection.__post_init__(self)
        if not self.lipschitz_coef >= 0:
            raise ValueError(f"lipschitz_coef: expected >= 0, got {self.lipschitz_coef}")


@dataclass(frozen=True, slots=True)
class _AdversaryFile:
    name: str
    robot: str
    policy: str
    seed: int
    run_dir: str
    export_dir: str
    adversary: AdversarySection
    reward: AdversaryReward
    task: TaskConfig
    runner: RunnerSection
    actor: ActorSection
    critic: CriticSection
    algorithm: LipschitzAlgorithmSection
    num_threads: int = 2

    def __post_init__(self) -> None:
        check_run_file(self.seed, self.num_threads)


@dataclass(frozen=True, slots=True)
class AdversaryTrainConfig:
    path: Path
    name: str
    robot_file: Path
    robot: RobotConfig
    policy_contract: PolicyContract
    seed: int
    run_dir: Path
    export_dir: Path
    adversary: AdversarySection
    terms: tuple[AdversaryTerm, ...]
    obs_clip: float
    observation_table: dict[str, Any]        # as written, for the exported contract
    reward: AdversaryReward
    task: TaskConfig
    runner: RunnerSection
    actor: ActorSection
    critic: CriticSection
    algorithm: LipschitzAlgorithmSection
    num_threads: int

    @property
    def envelope(self) -> EnvelopeConfig:
        return self.robot.attack.scaled(self.adversary.envelope_scale)

    @property
    def output_index(self) -> np.ndarray:
        return output_indices(self.adversary.outputs, str(self.path))

    @property
    def decision_steps(self) -> int:
        return round(1.0 / (self.adversary.rate_hz * self.policy_contract.control_period_s))

    def rsl_rl_cfg(self) -> dict[str, Any]:
        return {
            "num_steps_per_env": self.runner.num_steps_per_env,
            "save_interval": self.runner.save_interval,
            "obs_groups": {"actor": ["adversary"], "critic": ["adversary"]},
            "actor": to_builtin(self.actor),
            "critic": to_builtin(self.critic),
            "algorithm": {**to_builtin(self.algorithm), "rnd_cfg": None, "symmetry_cfg": None},
            "check_for_nan": True,
        }

    def resolved(self) -> dict[str, Any]:
        return {"name": self.name, "config": str(self.path), "robot": str(self.robot_file),
                "policy": str(self.policy_contract.path), "seed": self.seed, "num_threads": self.num_threads,
                "adversary": to_builtin(self.adversary), "observation": self.observation_table,
                "reward": to_builtin(self.reward), "envelope": to_builtin(self.envelope),
                "task": to_builtin(self.task), "runner": to_builtin(self.runner), **self.rsl_rl_cfg()}


def task_from_contract(task: TaskConfig, contract: PolicyContract, robot: RobotConfig) -> TaskConfig:
    """The environment's task with everything the policy contract fixes taken from the contract.

    Refuses a policy the batch environment cannot run as the daemon would (another layout, a history,
    a recurrent network, per-joint gains, or another control period).
    """
    where = f"{contract.path}"
    names = tuple(t.name for t in contract.terms)
    if names != LEGGED_GYM_TERMS or contract.history_length != 1 or contract.recurrent:
        raise ContractError(f"{where}: the batch environment builds legged_gym's 48-value observation "
                            f"{list(LEGGED_GYM_TERMS)} without history; this policy has {list(names)}, history "
                            f"{contract.history_length}{', recurrent' if contract.recurrent else ''}")
    for gain in ("kp", "kd"):
        values = getattr(contract, gain)
        if not np.allclose(values, values[0]):
            raise ContractError(f"{where} {gain}: the batch environment uses one gain for every joint, got "
                                f"{values.tolist()}")
    decimation = contract.control_period_s / robot.model.physics_dt_s
    if abs(decimation - round(decimation)) > 1e-6:
        raise ContractError(f"{where} control_period_s {contract.control_period_s}: expected a whole number of "
                            f"physics steps of {robot.model.physics_dt_s} s")
    scale = {t.name: t.scale for t in contract.terms}
    return dataclasses.replace(
        task, kp=float(contract.kp[0]), kd=float(contract.kd[0]), action_scale=contract.action_scale,
        clip_actions=contract.action_clip, clip_obs=contract.obs_clip, decimation=round(decimation),
        lin_vel_scale=float(scale["base_lin_vel"][0]), ang_vel_scale=float(scale["base_ang_vel"][0]),
        dof_pos_scale=float(scale["dof_pos"][0]), dof_vel_scale=float(scale["dof_vel"][0]),
        command_scales=tuple(float(v) for v in scale["commands"]), max_push_force_n=0.0,
        fall_tilt_deg=robot.fall_tilt_deg)


def load_adversary_config(path: Path | str, **overrides: Any) -> AdversaryTrainConfig:
    """Load an adversary training config, its robot file and the policy contract it attacks.

    `overrides`: seed, run_dir, export_dir, policy (a contract path), max_iterations, num_envs, lipschitz_coef.
    """
    path = Path(path).resolve()
    raw = load_toml(path, "adversary training config")
    task_raw = raw.setdefault("task", {})
    if given := [k for k in _FROM_CONTRACT if k in task_raw]:
        raise ConfigError(f"{path} [task] {given}: these come from the policy contract (and the robot file's fall "
                          "angle); remove them here")
    observation = raw.pop("observation", None)
    if not isinstance(observation, dict):
        raise ConfigError(f"{path} [observation]: expected a table with clip and terms (docs/adversaries.md)")
    for key in ("seed", "run_dir", "export_dir", "policy"):
        if overrides.get(key) is not None:
            raw[key] = overrides[key] if key == "seed" else str(Path(overrides[key]).resolve())
    if overrides.get("max_iterations") is not None:
        raw.setdefault("runner", {})["max_iterations"] = overrides["max_iterations"]
    if overrides.get("num_envs") is not None:
        task_raw["num_envs"] = overrides["num_envs"]
    if overrides.get("lipschitz_coef") is not None:
        raw.setdefault("algorithm", {})["lipschitz_coef"] = overrides["lipschitz_coef"]
    f = build(_AdversaryFile, raw, str(path))
    robot_file = (path.parent / f.robot).resolve()
    robot = load_robot_config(robot_file)
    check_envelope_scale(robot, f.adversary.envelope_scale, f"{path} [adversary]")
    policy_path = (path.parent / f.policy).resolve()
    contract = load_contract(policy_path, robot.joint_names, _contract_period(policy_path))
    if contract.format != "torchscript":
        raise ConfigError(f"{path} policy: expected a TorchScript policy's contract (the batch environment runs "
                          f"it with torch), got a {contract.format} one")
    task = task_from_contract(f.task, contract, robot)
    for key in COMMAND_KEYS:   # drawn beyond the policy's range, a command is clipped in silence where it observes it
        (low, high), (p_low, p_high) = getattr(task, key), contract.command_ranges[key]
        if low < p_low or high > p_high:
            raise ConfigError(f"{path} [task] {key} = {[low, high]}: expected within the attacked policy's command "
                              f"range {[p_low, p_high]} ({policy_path} [commands])")
    for term in observation.get("terms") or []:
        # "default_joint_angles": the policy's default pose, in its joint order, written out in the export
        if isinstance(term, dict) and term.get("offset") == "default_joint_angles":
            term["offset"] = contract.default_joint_angles.tolist()
    try:   # the contract's own vocabulary and checks; a config's mistake is a ConfigError
        output_indices(f.adversary.outputs, str(path))
        obs_clip, terms = observation_from_table(observation, f.adversary.outputs, contract.joint_names, str(path))
    except ContractError as exc:
        raise ConfigError(str(exc)) from None
    run_dir, export_dir = (path.parent / f.run_dir).resolve(), (path.parent / f.export_dir).resolve()
    check_output_dirs(path, run_dir=run_dir, export_dir=export_dir)
    cfg = AdversaryTrainConfig(
        path=path, name=f.name, robot_file=robot_file, robot=robot, policy_contract=contract, seed=f.seed,
        run_dir=run_dir, export_dir=export_dir,
        adversary=f.adversary, terms=terms, obs_clip=float(obs_clip), observation_table=observation, reward=f.reward,
        task=task, runner=f.runner, actor=f.actor, critic=f.critic, algorithm=f.algorithm, num_threads=f.num_threads)
    ticks = 1.0 / (f.adversary.rate_hz * contract.control_period_s)
    if ticks < 1 - 1e-6 or abs(ticks - round(ticks)) > 1e-6 * ticks:
        raise ConfigError(f"{path} [adversary] rate_hz {f.adversary.rate_hz:g}: expected the policy's rate "
                          f"({1 / contract.control_period_s:g} Hz) or a whole fraction of it")
    return cfg


def _contract_period(path: Path) -> float:
    """The policy's own control period: the environment runs it at that rate, whatever a run config says."""
    try:
        period = load_toml(path, "policy contract", ContractError)["policy"]["control_period_s"]
    except (KeyError, TypeError) as exc:
        raise ContractError(f"{path}: cannot read [policy] control_period_s ({exc})") from None
    if not isinstance(period, (int, float)) or not period > 0:
        raise ContractError(f"{path} [policy] control_period_s: expected a number > 0, got {period!r}")
    return float(period)
