"""`locokit robustify`: finetune a locomotion policy with some of its environments under a frozen adversary.

The paper's patch step: the policy's own task, rewards and PPO (its training config), warm-started — the
actor (normaliser, MLP) from the exported TorchScript file, the critic from the training checkpoint when one
is given, else fitted first for `critic_warmup_iterations` with the actor frozen (an exported policy carries
no critic) — with `adversary_fraction` of the environments (default 5 %) attacked by the adversary through
the envelope, as the daemon would apply it, and the rest under the task's usual randomisation and pushes,
their actions held near the start policy's by `anchor_coef` (deploy/training/anchor.py) when it is > 0.
The result is exported with its contract, like a trained policy, and its card says how it was made.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict

from attacker.adversary import AdversaryNetwork
from attacker.adversary_contract import AdversaryContract, load_adversary_contract
from bus.errors import ConfigError, ContractError
from bus.files import existing_file
from bus.records import build, load_toml
from deploy.contract import PolicyContract, load_contract
from deploy.training.anchor import install_anchor
from deploy.training.attack_batch import BatchAttack
from deploy.training.config import (
    SymmetrySection,
    TrainConfig,
    check_envelope_scale,
    check_run_file,
    load_train_config,
)
from deploy.training.export import checkpoint_infos
from deploy.training.push_screen import PushScreen, checkpoint_number, screen_checkpoints
from deploy.training.vec_env import RslVecEnv
from sim_bridge.batch_env import BatchEnv


@dataclass(frozen=True, slots=True)
class SelectSection:
    """[select]: every checkpoint from `from_checkpoint` on goes through the batched push screen
    (deploy/training/push_screen.py) as it is saved, and the one that falls least is exported, the later of a tie
    (with `stop_when_none_fall`, the first in which none fell ends the finetune); without [select], the last.
    The limits, each 0 for off, are issue 3's other bars as the screen measures them: a checkpoint outside one is
    neither stopped at nor chosen while another is within them all."""

    trials: int = 1024          # per checkpoint, half constant and half periodic, the same trials for each
    seed: int = 1000            # the screen's: none of eval-policy's, so the choice is made on none of its trials
    from_checkpoint: int = 200  # model_<N>.pt with N >= this (N counts the critic's warm-up iterations)
    stop_when_none_fall: bool = False  # end the finetune at the first screened checkpoint in which no trial fell
    max_tracking_rmse: float = 0.0  # m/s: linear RMSE over eval-policy's 45-command tracking grid, batched
    max_yaw_rmse: float = 0.0       # rad/s: yaw-rate RMSE over the same grid
    max_walk_error: float = 0.0     # m/s: |mean forward speed - 0.4| in eval-policy's 60 s walk, batched; and no fall

    def __post_init__(self) -> None:
        if not (self.trials >= 2 and self.trials % 2 == 0):
            raise ValueError(f"trials: expected an even number >= 2 (half of each kind), got {self.trials}")
        if self.from_checkpoint < 0:
            raise ValueError(f"from_checkpoint: expected >= 0, got {self.from_checkpoint}")
        for key, (unit, _, _) in _LIMITS.items():
            if getattr(self, key) < 0:
                raise ValueError(f"{key}: expected >= 0 {unit} (0: off), got {getattr(self, key)}")

    def limits(self) -> list[str]:
        """The limits that are on, in words."""
        from deploy.policy_eval import EvalSettings  # the walk screen_walk runs; lazy, as there: it pulls the daemon

        walk = EvalSettings().walk_command[0]
        return [words.format(getattr(self, key), walk=walk) for key, (_, words, _) in _LIMITS.items()
                if getattr(self, key) > 0]

    def meets(self, row: dict[str, Any]) -> bool:
        """A screened checkpoint's row is within every limit that is on."""
        return all(getattr(self, key) <= 0 or figure(row) <= getattr(self, key)
                   for key, (_, _, figure) in _LIMITS.items())

    def stops_at(self, row: dict[str, Any]) -> bool:
        """`stop_when_none_fall` ends the finetune at this row: none fell, and it is within the limits."""
        return self.stop_when_none_fall and row["falls"] == 0 and self.meets(row)


# [select]'s limits: unit, words, and the screened row's figure (a fallen walk is outside any walk limit)
_LIMITS: dict[str, tuple[str, str, Callable[[dict[str, Any]], float]]] = {
    "max_tracking_rmse": ("m/s", "tracking within {:g} m/s", lambda row: row["tracking"]["rmse_lin"]),
    "max_yaw_rmse": ("rad/s", "yaw within {:g} rad/s", lambda row: row["tracking"]["rmse_yaw"]),
    "max_walk_error": ("m/s", "walking within {:g} m/s of {walk:g} m/s",
                       lambda row: math.inf if row["walk"]["fell"] else row["walk"]["speed_error"]),
}


@dataclass(frozen=True, slots=True)
class _RobustifyFile:
    name: str
    train_config: str            # the policy's training config: task, rewards, networks, PPO
    policy: str                  # the exported policy's contract (TorchScript), warm start of the actor
    adversary: str               # the frozen adversary's contract
    seed: int
    run_dir: str
    export_dir: str
    max_iterations: int          # finetuning iterations, after the critic's warm-up
    checkpoint: str = ""         # the policy's rsl_rl checkpoint (actor and critic); "" = the exported actor only
    critic_warmup_iterations: int = 20
    adversary_fraction: float = 0.05
    envelope_scale: float = 1.0
    init_std: float = 0.3        # the action noise finetuning starts with (an export keeps no std)
    learning_rate: float = 1.0e-4
    schedule: str = "adaptive"   # "fixed": finetune at learning_rate; "adaptive": rsl_rl moves it by the KL
    anchor_coef: float = 0.0     # > 0: hold the actor near its start on the unattacked envs (deploy/training/anchor)
    push_force_scale: float = 1.0  # the task's random pushes go up to this x the robot's max_push_force_n
    symmetry: SymmetrySection | None = None  # [symmetry]: mirror the finetune's batches; else the train config's
    select: SelectSection | None = None      # [select]: export the checkpoint the push screen ranks first

    def __post_init__(self) -> None:
        check_run_file(self.seed)
        checks = {"max_iterations": (self.max_iterations >= 1, ">= 1"),
                  "critic_warmup_iterations": (self.critic_warmup_iterations >= 0, ">= 0"),
                  "adversary_fraction": (0 <= self.adversary_fraction <= 1, "0 to 1"),
                  "envelope_scale": (self.envelope_scale >= 0, ">= 0"), "init_std": (self.init_std > 0, "> 0"),
                  "learning_rate": (self.learning_rate > 0, "> 0"),
                  "schedule": (self.schedule in ("fixed", "adaptive"), "fixed or adaptive"),
                  "push_force_scale": (self.push_force_scale >= 0, ">= 0"),
                  "anchor_coef": (self.anchor_coef >= 0, ">= 0")}
        if bad := [f"{k}: expected {want}, got {getattr(self, k)!r}" for k, (ok, want) in checks.items() if not ok]:
            raise ValueError("; ".join(bad))
        if self.anchor_coef > 0 and self.adversary_fraction == 1:   # the anchor holds the unattacked envs only
            raise ValueError(f"anchor_coef = {self.anchor_coef!r} with adversary_fraction = 1: no environment is "
                             "left unattacked to anchor; expected anchor_coef = 0 or adversary_fraction < 1")


@dataclass(frozen=True, slots=True)
class RobustifyConfig:
    path: Path
    file: _RobustifyFile
    train: TrainConfig           # the policy's config, with this run's seed, directories and iterations
    policy_contract: PolicyContract  # the start policy's, loaded and checked once (as an adversary config's)
    adversary: AdversaryContract
    checkpoint: Path | None
    task_overrides: dict[str, Any] = dataclasses.field(default_factory=dict)  # the file's [task] table

    @property
    def warmup(self) -> int:
        return 0 if self.checkpoint is not None else self.file.critic_warmup_iterations


def load_robustify_config(path: Path | str, **overrides: Any) -> RobustifyConfig:
    """`overrides`: adversary, policy, checkpoint (paths), adversary_fraction, anchor_coef, max_iterations, seed,
    run_dir, export_dir, num_envs. The file's optional [task] table replaces training-task values for the finetune
    (its commands, say); the push bound only through push_force_scale."""
    path = Path(path).resolve()
    raw = load_toml(path, "robustify config")
    for key in ("adversary", "policy", "checkpoint", "run_dir", "export_dir"):
        if overrides.get(key) is not None:
            raw[key] = str(Path(overrides[key]).resolve())
    for key in ("adversary_fraction", "anchor_coef", "max_iterations", "seed"):
        if overrides.get(key) is not None:
            raw[key] = overrides[key]
    task_table = raw.pop("task", {})
    if not isinstance(task_table, dict):
        raise ConfigError(f"{path} task: expected a [task] table of the training task's values, got {task_table!r}")
    if "max_push_force_n" in task_table:
        raise ConfigError(f"{path} [task] max_push_force_n: the push bound is the robot file's; finetune beyond it "
                          "with push_force_scale")
    f: _RobustifyFile = build(_RobustifyFile, raw, str(path))
    rel = path.parent
    warmup = 0 if f.checkpoint else f.critic_warmup_iterations
    last = warmup + f.max_iterations - 1   # the run's last checkpoint, model_<last>.pt
    if f.select is not None and f.select.from_checkpoint > last:
        raise ConfigError(f"{path} [select] from_checkpoint = {f.select.from_checkpoint}: expected at most {last}, "
                          f"the run's last checkpoint ({warmup} warm-up and {f.max_iterations} finetuning "
                          "iterations, counted from 0): no checkpoint would be screened")
    try:
        train = load_train_config(rel / f.train_config, seed=f.seed, run_dir=rel / f.run_dir,
                                  export_dir=rel / f.export_dir, max_iterations=warmup + f.max_iterations,
                                  num_envs=overrides.get("num_envs"), task=task_table, symmetry=f.symmetry)
    except ConfigError as exc:
        raise ConfigError(f"{path} (with its [task] over {f.train_config}): {exc}") from None
    check_envelope_scale(train.robot, f.envelope_scale, str(path))
    # A finetune may push harder than the robot's bound, for a margin at the bound; the bound itself (the
    # robot file's, what the evaluations push with) is unchanged.
    task = dataclasses.replace(train.task, max_push_force_n=f.push_force_scale * train.robot.max_push_force_n)
    train = dataclasses.replace(train, name=f.name, task=task,
                                algorithm=dataclasses.replace(train.algorithm, learning_rate=f.learning_rate,
                                                              schedule=f.schedule))
    policy = load_contract((rel / f.policy).resolve(), train.robot.joint_names,
                           train.task.decimation * train.robot.model.physics_dt_s)
    adversary = load_adversary_contract((rel / f.adversary).resolve())
    if adversary.joint_names and set(adversary.joint_names) != set(train.robot.joint_names):
        raise ContractError(f"{adversary.path}: its joints {list(adversary.joint_names)} are not the robot's "
                            f"{list(train.robot.joint_names)}")
    checkpoint = (rel / f.checkpoint).resolve() if f.checkpoint else None
    if checkpoint is not None:
        existing_file(checkpoint, f"{path} checkpoint")
    return RobustifyConfig(path=path, file=f, train=train, policy_contract=policy, adversary=adversary,
                           checkpoint=checkpoint, task_overrides=task_table)


class RobustifyEnv(RslVecEnv):
    """The policy's environments; the first `adversary_fraction` of them attacked by the frozen adversary."""

    def __init__(self, cfg: RobustifyConfig) -> None:
        t = cfg.train
        env = BatchEnv(t.robot.model, t.robot.joint_names, t.robot.default_joint_angles, t.task, seed=t.seed,
                       nthread=t.num_threads)
        n = env.num_envs
        attacked = np.arange(n) < math.ceil(cfg.file.adversary_fraction * n)
        c = cfg.adversary
        self.network = AdversaryNetwork(c)
        _check_joint_order(c, t.robot.joint_names)
        self.attack = BatchAttack(env, envelope=t.robot.attack.scaled(cfg.file.envelope_scale), outputs=c.outputs,
                                  output_index=c.output_index, terms=c.terms, obs_clip=c.obs_clip, attacked=attacked)
        self.ticks_per_decision = max(1, round(1.0 / (c.rate_hz * env.dt)))
        self._tick = 0
        self._proposal = np.zeros_like(self.attack.applied)
        super().__init__(env, t.resolved())
        self._attack_then_observe()

    def _attack_then_observe(self) -> None:
        # As the daemon's tick: the adversary decides from the state now, then the policy sees the attack.
        a = self.attack
        if self._tick % self.ticks_per_decision == 0 and a.attacked.any():
            obs = a.observe()[a.attacked]
            out = np.zeros_like(a.last_output)
            out[a.attacked] = np.clip(self.network.forward_batch(obs), -1.0, 1.0)
            a.last_output[a.attacked] = out[a.attacked]
            self._proposal = a.proposal(out)
        a.tick(self._proposal)
        self._obs = self._wrap(self.env.compute_observations())

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        _, rewards, dones, info = self.env.step(actions.detach().cpu().numpy())
        done = np.flatnonzero(dones)
        self.attack.reset(done)
        self._proposal[done] = 0.0
        self._tick += 1
        self._attack_then_observe()
        self.last_terms = info["terms"]
        extras = {"time_outs": torch.from_numpy(info["time_outs"])}
        return self._obs, torch.from_numpy(rewards.astype(np.float32)), torch.from_numpy(dones), extras


def _check_joint_order(c: AdversaryContract, joints: tuple[str, ...]) -> None:
    """The batch's joint arrays are in the policy's order; an adversary observing joints must use it too."""
    if c.joint_names and tuple(c.joint_names) != tuple(joints):
        raise ContractError(f"{c.path} [adversary] joint_names: robustification observes joints in the policy's "
                            f"order {list(joints)}; the adversary's are {list(c.joint_names)}")


def warm_start_from_export(cfg: RobustifyConfig):
    """The actor's normaliser and MLP from the exported TorchScript policy, its noise at `init_std`; the
    critic's normaliser from the actor's (both read the same observation). With a checkpoint: all of it."""
    def load(runner: OnPolicyRunner) -> None:
        if cfg.checkpoint is not None:
            from deploy.training.trainer import load_checkpoint

            load_checkpoint(runner, cfg.checkpoint, cfg.train.robot.name, actor=True, critic=True, optimizer=False)
        else:
            from deploy.policy import verified_torchscript

            contract = cfg.policy_contract
            exported = verified_torchscript(contract, cfg.train.robot.joint_names).state_dict()
            actor = runner.alg.actor
            own = actor.state_dict()
            missing = [k for k in exported if k not in own or own[k].shape != exported[k].shape]
            if missing:
                raise ContractError(f"{contract.policy_file}: its network does not fit the training config's actor "
                                    f"{list(cfg.train.actor.hidden_dims)} (mismatched: {missing[:4]})")
            actor.load_state_dict({**own, **exported})
            critic = runner.alg.critic
            if cfg.train.critic.obs_normalization and cfg.train.actor.obs_normalization:
                critic.obs_normalizer.load_state_dict(actor.obs_normalizer.state_dict())
        with torch.no_grad():
            dist = runner.alg.actor.distribution
            if hasattr(dist, "std_param"):
                dist.std_param.fill_(cfg.file.init_std)
            elif hasattr(dist, "log_std_param"):
                dist.log_std_param.fill_(math.log(cfg.file.init_std))
    return load


def robustify(cfg: RobustifyConfig, *, progress: bool = True, screen: CheckpointScreen | None = None):
    """Finetune; `screen` (the [select] screen) sees every checkpoint as it is saved and may end the run early."""
    from deploy.training.trainer import train

    env = RobustifyEnv(cfg)
    load = warm_start_from_export(cfg)

    def warm_start(runner: OnPolicyRunner) -> None:
        load(runner)
        if cfg.file.anchor_coef > 0:  # anchored to the policy as loaded
            install_anchor(runner.alg, torch.from_numpy(~env.attack.attacked), cfg.file.anchor_coef)

    return train(cfg.train, progress=progress, env=env, warm_start=warm_start,
                 actor_frozen_until=cfg.warmup,
                 infos={"robustify": {"adversary": str(cfg.adversary.path), "policy": str(cfg.policy_contract.path),
                                      "fraction": cfg.file.adversary_fraction, "warmup": cfg.warmup}},
                 on_checkpoint=screen)


SCREEN_FILE = "push_screen.json"   # in the run directory: the [select] screen's trials, falls and choice


class CheckpointScreen:
    """The [select] screen, called on each checkpoint as it is saved (`train`'s on_checkpoint) or on a finished
    run's: screens those numbered from `from_checkpoint` on, the same trials for each; True (stop training) at
    the first in which none fell when `stop_when_none_fall`."""

    def __init__(self, cfg: RobustifyConfig, log: Callable[[str], None] = print) -> None:
        if cfg.file.select is None:
            raise ConfigError(f"{cfg.path}: choosing a checkpoint needs a [select] table (trials, seed, "
                              "from_checkpoint)")
        self.cfg, self.select, self.log = cfg, cfg.file.select, log
        self.screen = PushScreen(trials=self.select.trials, seed=self.select.seed)
        self.rows: list[dict[str, Any]] = []

    def __call__(self, checkpoint: Path) -> bool:
        if checkpoint_number(checkpoint) < self.select.from_checkpoint:
            return False
        with torch.random.fork_rng(devices=[]):   # the screen's actor build must not move the finetune's stream
            self.rows += screen_checkpoints(self.cfg.train, [checkpoint], self.screen,
                                            self.cfg.policy_contract.command_ranges, self.log)
        row = self.rows[-1]
        if self.select.stops_at(row):
            self.log(f"push screen: none of {self.screen.trials} trials fell in {checkpoint.name}"
                     + "".join(f", {w}" for w in self.select.limits()) + ": stop_when_none_fall")
            return True
        return False

    def choose(self, last: Path) -> Path:
        """The checkpoint that fell least, the later of a tie (`last` when none was screened); writes
        push_screen.json beside the checkpoints."""
        if not self.rows:
            self.log(f"push screen: no checkpoint from {self.select.from_checkpoint} on; exporting {last.name}")
            return last
        within = [r for r in self.rows if self.select.meets(r)] or self.rows
        best = min(reversed(within), key=lambda r: r["falls"])   # the first minimum of the reversed: the latest
        run_dir = last.parent
        (run_dir / SCREEN_FILE).write_text(json.dumps(
            {"screen": dataclasses.asdict(self.screen), "robot_push_bound_n": self.cfg.train.robot.max_push_force_n,
             "rows": self.rows, "chosen": best["checkpoint"]}, indent=1) + "\n")
        self.log(f"push screen: chose {best['checkpoint']} ({best['falls']} of {self.screen.trials} fell)")
        return run_dir / best["checkpoint"]


def select_checkpoint(cfg: RobustifyConfig, last: Path | None = None,
                      log: Callable[[str], None] = print) -> tuple[Path, list[dict[str, Any]]]:
    """The [select] screen over a run directory's checkpoints up to `last` (default: the latest there), as the
    finetune would have run it; returns the chosen checkpoint and the rows."""
    screen = CheckpointScreen(cfg, log)
    run_dir = cfg.train.run_dir
    found = sorted(run_dir.glob("model_*.pt"), key=checkpoint_number)
    if last is None:   # the run's own last checkpoint: a longer earlier run in the directory may have left later ones
        it = _last_logged_iteration(run_dir)
        last = run_dir / f"model_{it}.pt" if it is not None else None
        if last is None or not last.is_file():
            if not found:
                raise ConfigError(f"{run_dir}: no model_<N>.pt checkpoints to choose from")
            last = found[-1]
    for path in [p for p in found if checkpoint_number(p) < checkpoint_number(last)] + [last]:
        if screen(path):
            last = path
            break
    return screen.choose(last), screen.rows


def _finetuned(cfg: RobustifyConfig, checkpoint: Path) -> str:
    """The finetuning iterations behind `checkpoint` (of the config's, when it is not the last)."""
    it = checkpoint_infos(checkpoint).get("iteration")
    done = it + 1 - cfg.warmup if it is not None else cfg.file.max_iterations
    return str(done) if done == cfg.file.max_iterations else f"{done} (of up to {cfg.file.max_iterations})"


def _last_logged_iteration(run_dir: Path) -> int | None:
    lines = (run_dir / "progress.jsonl").read_text().splitlines() if (run_dir / "progress.jsonl").is_file() else []
    return json.loads(lines[-1])["iteration"] if lines else None


def _screen_words(cfg: RobustifyConfig, checkpoint: Path, rows: list[dict[str, Any]]) -> str:
    s = cfg.file.select
    table = ", ".join(f"`{r['checkpoint']}` {r['falls']} (tracking {r['tracking']['rmse_lin']:.3f} m/s, walk "
                      f"{r['walk']['mean_velocity'][0]:.3f} m/s)" for r in rows)
    last = rows[-1]
    stopped = last["checkpoint"] == checkpoint.name and s.stops_at(last)
    within = " and it within the limits" if s.limits() else ""
    return (f"\nExported `{checkpoint.name}`, the checkpoint that fell least in the batched push screen "
            f"(deploy/training/push_screen.py: {s.trials} trials of the daemon's push suite in the training physics, "
            f"half constant and half at 0.5 Hz, up to the robot's {cfg.train.robot.max_push_force_n:g} N, seed "
            f"{s.seed}; the later of a tie"
            + (f"; among those {', '.join(s.limits())}" if s.limits() else "")
            + ")" + (f"; the finetune stopped there, none of them having fallen{within} (`stop_when_none_fall`)"
                     if stopped else "")
            + f". Falls per screened checkpoint: {table}.\n")


def _symmetry_words(s: SymmetrySection) -> str:
    words = ["mirrored samples in every mini-batch"] if s.use_data_augmentation else []
    if s.use_mirror_loss:
        words.append(f"mirror loss × {s.mirror_loss_coeff:g}")
    return ", ".join(words)


def export_robust(cfg: RobustifyConfig, checkpoint: Path,
                  screen_rows: list[dict[str, Any]] | None = None) -> dict[str, Path]:
    """The finetuned policy as a trained one is exported (TorchScript, ONNX, contracts, card), and the card
    says it was robustified, against what and from what, and (`screen_rows`) how the checkpoint was chosen."""
    from deploy.training.export import CARD, export_checkpoint, relative_to_cwd, split_kept

    # The contract names the commands the policy is deployed for: its start policy's, not a finetune's narrower
    # [task] draw; the finetuned policy is measured over those (eval-policy's tracking grid spans them).
    start = cfg.policy_contract.command_ranges
    deployed = dataclasses.replace(cfg.train, task=dataclasses.replace(cfg.train.task, **{
        k: tuple(start[k]) for k in ("lin_vel_x", "lin_vel_y", "ang_vel_z")}))
    written = export_checkpoint(deployed, checkpoint)
    card = cfg.train.export_dir / CARD
    config = relative_to_cwd(cfg.path)
    generated, kept = split_kept(card.read_text())  # kept: the notes and evaluation of a re-export of the same network
    lines = generated.rstrip().splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("Trained and exported by"))
    lines[first] = (f"Finetuned and exported by `locokit robustify --config {config}` (seed {cfg.file.seed}), on the "
                     f"task, rewards and PPO of `{relative_to_cwd(cfg.train.path)}`.")
    text = "\n".join(lines) + "\n"
    start_file = cfg.policy_contract.path
    text += (f"\nRobustified from `{start_file.name}` in `{start_file.parent.name}` against "
             f"`{cfg.adversary.path.parent.name}/{cfg.adversary.path.name}`: {cfg.file.adversary_fraction:.0%} of the "
             f"environments attacked (envelope × {cfg.file.envelope_scale:g}), {cfg.warmup} critic warm-up "
             f"iterations then {_finetuned(cfg, checkpoint)} of finetuning at learning rate {cfg.file.learning_rate:g} "
             f"({cfg.file.schedule} schedule), "
             f"initial action std {cfg.file.init_std:g}, the task's pushes up to "
             f"{cfg.train.task.max_push_force_n:g} N ({cfg.file.push_force_scale:g} × the robot's bound)"
             + (f", anchored to the start policy on the unattacked environments (coef {cfg.file.anchor_coef:g})"
                if cfg.file.anchor_coef > 0 else "")
             + (f", with left-right symmetry ({_symmetry_words(cfg.train.symmetry)})"
                if cfg.train.symmetry is not None else "") + ".\n")
    if cfg.task_overrides:
        text += ("The finetune's task differs from the training config's in: "
                 + ", ".join(f"`{k} = {v}`" for k, v in cfg.task_overrides.items()) + "; the contract keeps the "
                 "start policy's command ranges (" + ", ".join(f"{k} {list(v)}" for k, v in start.items()) + ").\n")
    if screen_rows:
        text += _screen_words(cfg, checkpoint, screen_rows)
    card.write_text(text + (f"\n{kept}\n" if kept else ""))
    return written
