"""PPO training of a locomotion policy with rsl_rl on the batched MuJoCo environment.

rsl_rl's `OnPolicyRunner` builds the networks, the PPO algorithm and the checkpoint format; the loop is
the runner's own (act, step, process, returns, update), written out here so that the log is one JSON
line per iteration (reward terms, episode length, samples/s, losses) under a progress bar, instead of the
runner's 30-line console block and TensorBoard. Checkpoints are rsl_rl's, plus the random generators'
state, so that `--resume` continues the same run: same networks, optimiser, iteration count and generators
(the environments start fresh episodes).

Run directory layout:
    config.json         the resolved config
    progress.jsonl      one line per iteration
    model_<it>.pt       checkpoints (rsl_rl format)
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner
from tqdm import tqdm

from bus.errors import ConfigError
from bus.files import existing_file
from deploy.training.config import TrainConfig
from deploy.training.symmetry import JointMirror
from deploy.training.vec_env import RslVecEnv
from deploy.training.versions import library_versions, resumed_versions
from sim_bridge.batch_env import BatchEnv


@dataclass(frozen=True, slots=True)
class TrainResult:
    run_dir: Path
    checkpoint: Path
    iterations: int         # completed, in total (including those before a resume)
    samples: int            # policy steps over all environments, in total
    wall_time_s: float      # training time, in total
    last: dict[str, Any]    # the final iteration's log line


def make_env(cfg: TrainConfig) -> RslVecEnv:
    r = cfg.robot
    env = BatchEnv(r.model, r.joint_names, r.default_joint_angles, cfg.task, seed=cfg.seed, nthread=cfg.num_threads)
    return RslVecEnv(env, cfg.resolved())


def make_runner(cfg: TrainConfig, env: RslVecEnv) -> tuple[OnPolicyRunner, str]:
    """rsl_rl's runner with nothing logged by it; returns it and its printed model description."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):  # it prints the networks; they go to the run dir instead
        runner = OnPolicyRunner(env, cfg.rsl_rl_cfg(), log_dir=None, device="cpu")
    return runner, printed.getvalue()


class _IterationStats:
    """Per-iteration means: reward terms per second over every environment and step (scale and dt included);
    return and length over the episodes that ended in the iteration."""

    def __init__(self, num_envs: int, dt: float) -> None:
        self.dt = dt
        self.reward_sum, self.length = np.zeros(num_envs), np.zeros(num_envs, dtype=np.int64)
        self.clear()

    def clear(self) -> None:
        self.returns: list[np.ndarray] = []
        self.lengths: list[np.ndarray] = []
        self.terms: dict[str, float] = {}
        self.step_rewards: list[float] = []
        self.time_outs = 0

    def add(self, rewards: np.ndarray, dones: np.ndarray, time_outs: np.ndarray, terms: dict) -> None:
        self.reward_sum += rewards
        self.length += 1
        self.step_rewards.append(float(rewards.mean()))
        for k, v in terms.items():
            self.terms[k] = self.terms.get(k, 0.0) + float(v.mean())
        done = np.flatnonzero(dones)
        self.time_outs += int(time_outs.sum())
        if len(done):
            self.returns.append(self.reward_sum[done].copy())
            self.lengths.append(self.length[done].copy())
            self.reward_sum[done], self.length[done] = 0.0, 0

    def summary(self) -> dict[str, Any]:
        returns = np.concatenate(self.returns) if self.returns else np.zeros(0)
        lengths = np.concatenate(self.lengths) if self.lengths else np.zeros(0)
        seconds = len(self.step_rewards) * self.dt
        return {
            "episodes": len(returns), "time_outs": self.time_outs,
            "mean_step_reward": float(np.mean(self.step_rewards)) if self.step_rewards else math.nan,
            "mean_episode_reward": float(returns.mean()) if len(returns) else None,
            "mean_episode_length_s": float(lengths.mean() * self.dt) if len(lengths) else None,
            **{f"rew_{k}": v / seconds for k, v in sorted(self.terms.items())},
        }


def rng_state(env: Any) -> dict[str, Any]:
    return {"numpy": env.env.rng.bit_generator.state, "torch": torch.get_rng_state()}


def _restore_rng(env: Any, state: dict[str, Any] | None) -> None:
    if state:
        env.env.rng.bit_generator.state = state["numpy"]
        torch.set_rng_state(state["torch"])


def train(cfg: TrainConfig, *, resume: Path | None = None, progress: bool = True,
          echo: Callable[[str], None] | None = None, env: RslVecEnv | None = None,
          warm_start: Callable[[OnPolicyRunner], None] | None = None, actor_frozen_until: int = 0,
          infos: dict[str, Any] | None = None, on_checkpoint: Callable[[Path], bool] | None = None) -> TrainResult:
    """Train `cfg.runner.max_iterations` iterations (from a checkpoint's iteration + 1 with `resume`).

    Writes the run directory described in the module docstring; returns the final checkpoint.
    Finetuning (`locokit robustify`) passes its own environment, a `warm_start` that loads the networks into
    the fresh runner, and `actor_frozen_until`: iterations before it train the critic alone.
    `infos` go into every checkpoint's infos. `on_checkpoint` is called with each checkpoint as it is saved;
    True ends the training there (robustify's [select] screen).
    """
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    env = env if env is not None else make_env(cfg)
    if cfg.symmetry is not None:  # symmetry.augment reads it from the environment rsl_rl hands it
        env.mirror = JointMirror.of(cfg.robot)
    runner, description = make_runner(cfg, env)
    if warm_start is not None and resume is None:
        warm_start(runner)
    alg = runner.alg
    run_dir = cfg.run_dir
    log_path = run_dir / "progress.jsonl"

    start_it, samples0, wall0, versions = 0, 0, 0.0, library_versions()
    if resume is not None:
        start_it, samples0, wall0, versions = resume_run(runner, env, resume, cfg.name, cfg.robot.name)
    elif cfg.runner.init_at_random_ep_len:
        env.env.episode_length[:] = env.env.rng.integers(0, env.max_episode_length, env.num_envs)
    total_it = cfg.runner.max_iterations
    prepare_run_dir(run_dir, description, cfg.resolved(), resumed=resume is not None, start_it=start_it,
                    total_it=total_it)
    per_iter = cfg.runner.num_steps_per_env * env.num_envs
    stats = _IterationStats(env.num_envs, env.env.dt)
    echo = echo or tqdm.write
    obs = env.get_observations()
    alg.train_mode()
    samples, wall = samples0, wall0
    line: dict[str, Any] = {}
    checkpoint: Path | None = Path(resume) if resume is not None else None
    bar = tqdm(total=total_it, initial=start_it, disable=not progress, unit="it", dynamic_ncols=True,
               desc=cfg.name)

    def save(it: int) -> Path:
        path = run_dir / f"model_{it}.pt"
        runner.current_learning_iteration = it
        runner.save(str(path), infos={"iteration": it, "samples": samples, "wall_time_s": wall,
                                      "config_name": cfg.name, "robot": cfg.robot.name, "rng": rng_state(env),
                                      "versions": versions,
                                      **(infos or {})})
        return path

    try:
        for it in range(start_it, total_it):
            for p in alg.actor.parameters():
                p.requires_grad_(it >= actor_frozen_until)
            t0 = time.perf_counter()
            with torch.inference_mode():
                for _ in range(cfg.runner.num_steps_per_env):
                    actions = alg.act(obs)
                    obs, rewards, dones, extras = env.step(actions)
                    alg.process_env_step(obs, rewards, dones, extras)
                    stats.add(rewards.numpy(), dones.numpy(), extras["time_outs"].numpy(), env.last_terms)
                t1 = time.perf_counter()
                alg.compute_returns(obs)
            losses = alg.update()
            t2 = time.perf_counter()
            samples += per_iter
            wall += t2 - t0
            line = {"iteration": it, "samples": samples, "wall_time_s": round(wall, 3),
                    "collect_s": round(t1 - t0, 4), "learn_s": round(t2 - t1, 4),
                    "samples_per_s": round(per_iter / (t2 - t0), 1), **stats.summary(),
                    **{f"loss_{k}": float(v) for k, v in losses.items()},
                    "learning_rate": float(alg.learning_rate),
                    "action_std": float(alg.get_policy().output_std.detach().mean())}
            stats.clear()
            with log_path.open("a") as fh:
                fh.write(json.dumps(line) + "\n")
            bar.update(1)
            bar.set_postfix(rew=_fmt(line["mean_episode_reward"]), len_s=_fmt(line["mean_episode_length_s"]),
                            sps=f"{line['samples_per_s']:.0f}", refresh=False)
            if it % cfg.runner.log_interval == 0 or it == total_it - 1:
                echo(format_line(line))
            if it % cfg.runner.save_interval == 0 or it == total_it - 1:
                checkpoint = save(it)
                if on_checkpoint is not None and on_checkpoint(checkpoint):
                    echo(f"stopped early, after iteration {it} ({checkpoint.name})")
                    break
    except KeyboardInterrupt:  # keep what was learned: a checkpoint of the last finished iteration
        if line and checkpoint != run_dir / f"model_{line['iteration']}.pt":  # not saved yet
            checkpoint = save(line["iteration"])
        # A finetune (warm_start: robustify) has no --resume; train-policy's continues from the checkpoint.
        echo(f"interrupted; last checkpoint {checkpoint}"
             + (f" (continue with --resume {checkpoint})" if warm_start is None else ""))
        raise
    finally:
        bar.close()
    return TrainResult(run_dir=run_dir, checkpoint=checkpoint, iterations=line.get("iteration", total_it - 1) + 1,
                       samples=samples, wall_time_s=wall, last=line)


def _is_torchscript(path: Path) -> bool:
    """A TorchScript archive holds its code; a `torch.save` checkpoint, also a zip, does not."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any(name.endswith("/constants.pkl") or "/code/" in name for name in archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def load_checkpoint(runner: OnPolicyRunner, checkpoint: Path, robot: str, **load_cfg: bool) -> dict[str, Any]:
    """rsl_rl's `runner.load` of a checkpoint into this config's networks, refused as a ConfigError: a file that is not
    a checkpoint (torch's errors for a truncated file, random bytes or a TorchScript export vary), one whose networks
    do not fit, one trained on another robot (checkpoints name it since 2026-12-25), or one with non-finite weights.
    Returns the checkpoint's infos. Its callers refuse a missing file first, each in its own words."""
    if _is_torchscript(checkpoint):   # torch.load would warn, dispatch to torch.jit.load and fail without a word
        raise ConfigError(f"{checkpoint}: a TorchScript export (a policy.pt), not a training checkpoint; expected a "
                          "model_<iteration>.pt from the training run's directory")
    try:
        infos = runner.load(str(checkpoint), load_cfg=load_cfg or None)
    except Exception as exc:
        why = str(exc).splitlines()[0][:160] if str(exc) else "no message"
        raise ConfigError(f"{checkpoint}: not a training checkpoint of this config's networks "
                          f"({type(exc).__name__}: {why})") from None
    if not isinstance(infos, dict):
        raise ConfigError(f"{checkpoint}: not a locokit training checkpoint (its infos are {type(infos).__name__})")
    if infos.get("robot") not in (None, robot):
        raise ConfigError(f"{checkpoint}: a checkpoint of the {infos['robot']} robot, not of {robot}")
    nets = {"actor": runner.alg.actor, "critic": runner.alg.critic}
    if bad := [f"{n}.{k}" for n, net in nets.items() for k, v in net.state_dict().items()
               if v.is_floating_point() and not bool(torch.isfinite(v).all())]:
        raise ConfigError(f"{checkpoint}: non-finite weights in {bad[:4]}")
    return infos


def resume_run(runner: OnPolicyRunner, env: Any, resume: Path, name: str,
               robot: str) -> tuple[int, int, float, dict[str, str]]:
    """`--resume`: the checkpoint's networks, optimiser and generators into `runner` and `env` (whose `.env` is
    the batch environment); returns the first iteration to run, the samples and wall time so far, and the library
    versions to save (`resumed_versions`)."""
    existing_file(resume, "--resume")
    infos = load_checkpoint(runner, resume, robot)
    if infos.get("config_name") not in (None, name):
        raise ConfigError(f"--resume {resume}: a checkpoint of {infos['config_name']!r}, not {name!r}")
    _restore_rng(env, infos.get("rng"))
    start_it = int(infos.get("iteration", runner.current_learning_iteration)) + 1
    return (start_it, int(infos.get("samples", 0)), float(infos.get("wall_time_s", 0.0)),
            resumed_versions(infos.get("versions")))


def prepare_run_dir(run_dir: Path, description: str, resolved: dict[str, Any], *, resumed: bool, start_it: int,
                    total_it: int) -> None:
    """Refuse a resume with nothing left to train (before the directory changes), then write the networks'
    description, the resolved config, and a fresh log (or the log cut back to `start_it` on a resume)."""
    if start_it >= total_it:
        raise ConfigError(f"--resume: the checkpoint is at iteration {start_it - 1}; max_iterations {total_it} "
                          "leaves nothing to train (raise --max-iterations)")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "model.txt").write_text(description)
    log_path = run_dir / "progress.jsonl"
    if resumed:
        _truncate_log(log_path, start_it)
    else:
        log_path.write_text("")
    (run_dir / "config.json").write_text(json.dumps(resolved, indent=2, default=str))


def _truncate_log(path: Path, start_it: int) -> None:
    """Drop log lines from `start_it` on: a resume from an earlier checkpoint rewrites them."""
    if path.is_file():
        kept = [ln for ln in path.read_text().splitlines() if json.loads(ln)["iteration"] < start_it]
        path.write_text("".join(f"{ln}\n" for ln in kept))


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def format_line(line: dict[str, Any]) -> str:
    terms = " ".join(f"{k[4:]} {v:+.3f}" for k, v in line.items() if k.startswith("rew_"))
    return (f"it {line['iteration']:5d}  {line['samples'] / 1e6:6.2f}M samples  {line['wall_time_s']:7.0f} s  "
            f"{line['samples_per_s']:6.0f}/s  episode reward {_fmt(line['mean_episode_reward'])} "
            f"length {_fmt(line['mean_episode_length_s'])} s  std {line['action_std']:.2f}  | {terms}")


def load_actor(cfg: TrainConfig, checkpoint: Path) -> torch.nn.Module:
    """The deterministic actor of a checkpoint (observation normaliser included), as rsl_rl exports it."""
    existing_file(checkpoint, "checkpoint")
    small = _replace_num_envs(cfg, 1)
    env = make_env(small)
    runner, _ = make_runner(small, env)
    load_checkpoint(runner, checkpoint, cfg.robot.name, actor=True)
    return runner.alg.get_policy().as_jit().eval()


def _replace_num_envs(cfg: TrainConfig, num_envs: int) -> TrainConfig:
    return dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, num_envs=num_envs))
