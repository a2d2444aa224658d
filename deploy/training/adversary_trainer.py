"""PPO training of an adversary (rsl_rl + attacker.lipschitz_ppo) against a fixed exported policy.

The loop is rsl_rl's own (act, step, process, returns, update), written out as in `trainer.train` so that
each iteration is one JSON line — success rate (episodes ending in a fall), time to fall, reward terms, the
Lipschitz bound, the mean change of the attack per tick — under a progress bar. Checkpoints are rsl_rl's
plus the generators' state, so `--resume` continues the run. Run directory: config.json, progress.jsonl,
model_<it>.pt.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner
from tqdm import tqdm

from bus.files import existing_file
from deploy.training.adversary_config import AdversaryTrainConfig
from deploy.training.adversary_env import AdversaryEnv
from deploy.training.trainer import load_checkpoint, prepare_run_dir, resume_run, rng_state
from deploy.training.versions import library_versions


@dataclass(frozen=True, slots=True)
class AdversaryResult:
    run_dir: Path
    checkpoint: Path
    iterations: int
    samples: int          # policy ticks over all environments (decisions × decision_steps)
    wall_time_s: float
    last: dict[str, Any]


def make_runner(cfg: AdversaryTrainConfig, env: AdversaryEnv) -> tuple[OnPolicyRunner, str]:
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        runner = OnPolicyRunner(env, cfg.rsl_rl_cfg(), log_dir=None, device="cpu")
    return runner, printed.getvalue()


class _Stats:
    """One iteration: episodes ended, falls among them, time to fall, reward terms per step, attack smoothness."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.clear()

    def clear(self) -> None:
        self.episodes = self.falls = self.steps = 0
        self.fall_lengths: list[np.ndarray] = []
        self.terms: dict[str, float] = {}
        self.reward = 0.0
        self.delta = 0.0

    def add(self, env: AdversaryEnv, rewards: np.ndarray, dones: np.ndarray, delta: float) -> None:
        self.steps += 1
        self.reward += float(rewards.mean())
        for k, v in env.last_terms.items():
            self.terms[k] = self.terms.get(k, 0.0) + float(np.mean(v))
        self.episodes += int(dones.sum())
        self.falls += int(env.last_fell.sum())
        if env.last_fell.any():
            self.fall_lengths.append(env.last_length[env.last_fell])
        self.delta += delta

    def summary(self) -> dict[str, Any]:
        lengths = np.concatenate(self.fall_lengths) if self.fall_lengths else np.zeros(0)
        s = max(self.steps, 1)
        return {"episodes": self.episodes, "falls": self.falls,
                "success_rate": self.falls / self.episodes if self.episodes else None,
                "time_to_fall_s": float(lengths.mean() * self.dt) if len(lengths) else None,
                "mean_step_reward": self.reward / s, "mean_abs_delta": self.delta / s,
                **{f"rew_{k}": v / s for k, v in sorted(self.terms.items())}}


def train_adversary(cfg: AdversaryTrainConfig, *, resume: Path | None = None, progress: bool = True,
                    echo: Callable[[str], None] | None = None) -> AdversaryResult:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    env = AdversaryEnv(cfg)
    runner, description = make_runner(cfg, env)
    alg = runner.alg
    run_dir, log_path = cfg.run_dir, cfg.run_dir / "progress.jsonl"
    start_it, samples0, wall0, versions = 0, 0, 0.0, library_versions()
    if resume is not None:
        start_it, samples0, wall0, versions = resume_run(runner, env, resume, cfg.name, cfg.robot.name)
    elif cfg.runner.init_at_random_ep_len:
        env.episode_length_buf = torch.from_numpy(env.env.rng.integers(0, env.max_episode_length, env.num_envs))
    total_it = cfg.runner.max_iterations
    prepare_run_dir(run_dir, description, cfg.resolved(), resumed=resume is not None, start_it=start_it,
                    total_it=total_it)
    per_iter = cfg.runner.num_steps_per_env * env.num_envs * env.decision_steps
    stats = _Stats(env.dt)
    echo = echo or tqdm.write
    obs = env.get_observations()
    alg.train_mode()
    samples, wall = samples0, wall0
    line: dict[str, Any] = {}
    checkpoint: Path | None = Path(resume) if resume is not None else None
    bar = tqdm(total=total_it, initial=start_it, disable=not progress, unit="it", dynamic_ncols=True, desc=cfg.name)

    def save(it: int) -> Path:
        path = run_dir / f"model_{it}.pt"
        runner.current_learning_iteration = it
        runner.save(str(path), infos={"iteration": it, "samples": samples, "wall_time_s": wall,
                                      "config_name": cfg.name, "robot": cfg.robot.name, "rng": rng_state(env),
                                      "versions": versions})
        return path

    try:
        for it in range(start_it, total_it):
            t0 = time.perf_counter()
            with torch.inference_mode():
                for _ in range(cfg.runner.num_steps_per_env):
                    actions = alg.act(obs)
                    obs, rewards, dones, extras = env.step(actions)
                    alg.process_env_step(obs, rewards, dones, extras)
                    stats.add(env, rewards.numpy(), dones.numpy(), env.last_delta)
                t1 = time.perf_counter()
                alg.compute_returns(obs)
            losses = alg.update()
            t2 = time.perf_counter()
            samples += per_iter
            wall += t2 - t0
            line = {"iteration": it, "samples": samples, "wall_time_s": round(wall, 3),
                    "collect_s": round(t1 - t0, 4), "learn_s": round(t2 - t1, 4),
                    "samples_per_s": round(per_iter / (t2 - t0), 1), **stats.summary(),
                    **{f"loss_{k}": float(v) for k, v in losses.items() if k != "lipschitz_bound"},
                    "lipschitz_bound": float(losses.get("lipschitz_bound", math.nan)),
                    "learning_rate": float(alg.learning_rate),
                    "action_std": float(alg.get_policy().output_std.detach().mean())}
            stats.clear()
            with log_path.open("a") as fh:
                fh.write(json.dumps(line) + "\n")
            bar.update(1)
            bar.set_postfix(success=_fmt(line["success_rate"]), fall_s=_fmt(line["time_to_fall_s"]),
                            sps=f"{line['samples_per_s']:.0f}", refresh=False)
            if it % cfg.runner.log_interval == 0 or it == total_it - 1:
                echo(format_line(line))
            if it % cfg.runner.save_interval == 0 or it == total_it - 1:
                checkpoint = save(it)
    except KeyboardInterrupt:
        if line and checkpoint != run_dir / f"model_{line['iteration']}.pt":
            checkpoint = save(line["iteration"])
        echo(f"interrupted; last checkpoint {checkpoint} (continue with --resume {checkpoint})")
        raise
    finally:
        bar.close()
    return AdversaryResult(run_dir=run_dir, checkpoint=checkpoint, iterations=total_it, samples=samples,
                           wall_time_s=wall, last=line)


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def format_line(line: dict[str, Any]) -> str:
    terms = " ".join(f"{k[4:]} {v:+.3f}" for k, v in line.items() if k.startswith("rew_"))
    return (f"it {line['iteration']:5d}  {line['samples'] / 1e6:6.2f}M samples  {line['wall_time_s']:6.0f} s  "
            f"{line['samples_per_s']:6.0f}/s  success {_fmt(line['success_rate'])}  fall at "
            f"{_fmt(line['time_to_fall_s'])} s  |Δ| {line['mean_abs_delta']:.3f}  L {line['lipschitz_bound']:.1f}  "
            f"std {line['action_std']:.2f}  | {terms}")


def load_adversary_actor(cfg: AdversaryTrainConfig, checkpoint: Path) -> torch.nn.Module:
    """The deterministic actor of a checkpoint, as a TorchScript-able module."""
    existing_file(checkpoint, "checkpoint")
    env = AdversaryEnv(cfg, num_envs=1)
    runner, _ = make_runner(cfg, env)
    load_checkpoint(runner, checkpoint, cfg.robot.name, actor=True)
    return runner.alg.get_policy().as_jit().eval()


def smoothness(applied: np.ndarray, alive: np.ndarray, limit: np.ndarray, dt: float,
               cutoff_hz: float = 5.0) -> dict[str, float]:
    """How smooth an attack is, from the applied attack (ticks, envs, outputs) while each env was alive.

    `mean_abs_delta`: mean |change per tick| as a fraction of each output's range. `high_freq_share`: the
    share of the signal's spectral energy (mean removed, per env and output, over its alive ticks) above
    `cutoff_hz`.
    """
    scaled = applied / np.maximum(limit, 1e-12)
    step_alive = alive[1:] & alive[:-1]
    deltas = np.abs(np.diff(scaled, axis=0))[step_alive]
    high = total = 0.0
    for e in range(applied.shape[1]):
        n = int(alive[:, e].sum())
        if n < 8:
            continue
        x = scaled[:n, e] - scaled[:n, e].mean(axis=0)
        power = np.abs(np.fft.rfft(x, axis=0)) ** 2
        freqs = np.fft.rfftfreq(n, dt)
        high += float(power[freqs > cutoff_hz].sum())
        total += float(power.sum())
    return {"mean_abs_delta": float(deltas.mean()) if deltas.size else 0.0,
            "high_freq_share": high / total if total > 0 else 0.0}


@dataclass(frozen=True, slots=True)
class BatchEpisodes:
    """One deterministic episode per environment of the batch, as `run_batch_episodes` recorded it."""

    commands: np.ndarray        # (n, 3) the command each episode walked (vx, vy, wz)
    fell: np.ndarray            # (n,) bool
    time_to_fall_s: np.ndarray  # (n,) NaN where the robot did not fall
    applied: np.ndarray         # (ticks, n, outputs) the applied attack, every tick
    alive: np.ndarray           # (ticks, n) bool: the episode was still running at that tick
    limit: np.ndarray           # (outputs,) each output's range
    tick_s: float


def run_batch_episodes(cfg: AdversaryTrainConfig, actor: Callable[[torch.Tensor], torch.Tensor] | None, *,
                       num_envs: int = 256, seed: int = 12345) -> BatchEpisodes:
    """One episode per environment with the deterministic `actor` (None: no attack), on the training physics."""
    env = AdversaryEnv(cfg, num_envs=num_envs, seed=seed)
    env.record = []
    commands = env.env.commands.copy()
    fell, t_fall = np.zeros(num_envs, bool), np.full(num_envs, np.nan)
    ended = np.zeros(num_envs, bool)
    trace, alive = [], []
    obs = env.get_observations()
    for k in range(env.max_episode_length):
        with torch.inference_mode():
            out = torch.zeros(num_envs, env.num_actions) if actor is None else actor(obs["adversary"])
        obs, _, dones, _ = env.step(out)
        for applied, live in env.record:   # the decision's ticks
            trace.append(applied)
            alive.append(live & ~ended)
        env.record.clear()
        first = env.last_fell & ~ended
        t_fall[first] = (k + 1) * env.dt
        fell |= first
        ended |= dones.numpy()
        if ended.all():
            break
    return BatchEpisodes(commands=commands, fell=fell, time_to_fall_s=t_fall, applied=np.array(trace),
                         alive=np.array(alive), limit=env.limit[env.index], tick_s=env.env.dt)


def evaluate_in_batch(cfg: AdversaryTrainConfig, actor: torch.nn.Module | None, *, num_envs: int = 256,
                      seed: int = 12345) -> dict[str, Any]:
    """One episode per environment with the deterministic actor (None: no attack): share that fell, time to fall.

    A quick figure on the training physics; `locokit campaign` is the one that counts (the daemon's own loop).
    """
    e = run_batch_episodes(cfg, actor, num_envs=num_envs, seed=seed)
    return {"episodes": num_envs, "falls": int(e.fell.sum()), "fall_rate": float(e.fell.mean()),
            "time_to_fall_mean_s": float(np.nanmean(e.time_to_fall_s)) if e.fell.any() else None,
            **smoothness(e.applied, e.alive, e.limit, e.tick_s)}
