"""Trials of a policy in the daemon itself (lockstep, ground-truth state): walk, tracking, pushes.

Every trial is a fresh daemon session on the run config (its own seed): idle -> stand ramp -> walk,
commands as `TwistCommand`s and pushes as `Perturbation`s on the in-process bus, exactly as an operator
or an attack would send them. Velocities are the simulator's ground truth in the base frame, one sample
per tick; a fall is the daemon's own rule (trunk contact or tilt above the robot's fall_tilt_deg).

- walk: one command (default 0.4 m/s forward) for 60 s after the ramp; mean velocity over the 60 s
  after the first `settle_s`.
- tracking: a grid of commands over the policy's command ranges (lin_vel_y to ±0.5), one session each;
  RMSE of the base velocity against the command over the ticks after `settle_s`.
- push (the paper's ST1 and ST2): "constant" holds one random horizontal force for the whole trial,
  "periodic" draws a new one every 2 s (0.5 Hz); magnitudes U(0, max_push_force_n), directions
  U(-pi, pi), on the robot's base body, with a random command in the paper's command space.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import multiprocessing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bus import topics
from bus.errors import ConfigError
from bus.messages import GroundTruth, Perturbation, TwistCommand
from deploy.config import RunConfig
from deploy.contract import load_contract
from deploy.daemon import Daemon
from deploy.stack import build_stack

PUSH_KINDS = ("constant", "periodic")


@dataclass(frozen=True, slots=True)
class TrialResult:
    fell: bool
    fall_time_s: float | None
    command: tuple[float, float, float]
    velocity: np.ndarray     # (ticks, 3): vx, vy (m/s), wz (rad/s), base frame, ticks after the settle time
    tripped: str             # the daemon's trip rule if it damped, else ""


class DaemonSession:
    """One lockstep daemon session with a handle on the bus."""

    def __init__(self, cfg: RunConfig, seed: int, *, watch_truth: bool = True) -> None:
        """`watch_truth`: keep the truth stream for `run(keep=True)` (decoding it costs ~25 µs a tick)."""
        self.cfg = cfg
        self.stack = build_stack(cfg, lockstep=True, seed=seed)
        try:
            self.daemon = Daemon(cfg, self.stack, target_mode="walk")
            self.truth = (self.stack.transport.subscribe(topics.key(cfg.robot_id, "truth"), GroundTruth, "all")
                          if watch_truth else None)
        except BaseException:
            self.stack.close()
            raise
        self._keys = {name: topics.key(cfg.robot_id, name) for name in ("twist", "perturbation")}

    def __enter__(self) -> DaemonSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stack.close()

    def now(self) -> float:
        return self.stack.clock.now()

    def twist(self, command: Sequence[float]) -> None:
        vx, vy, wz = (float(c) for c in command)
        self.stack.transport.publish(self._keys["twist"], TwistCommand(t=self.now(), tick=self.daemon.tick_count,
                                                                       vx=vx, vy=vy, wz=wz))

    def push(self, force: Sequence[float]) -> None:
        body = self.cfg.robot.model.base_link
        self.stack.transport.publish(self._keys["perturbation"], Perturbation(
            t=self.now(), tick=self.daemon.tick_count, body=body, force=np.asarray(force, dtype=np.float64),
            torque=np.zeros(3)))

    def advance(self, duration_s: float) -> None:
        """Run the daemon for `duration_s`. Ctrl-C or SIGTERM damps the robot (the daemon's own handling) and then
        ends the session's whole evaluation here: a trial cut short must not be counted, nor the next one begun."""
        self.daemon.run(duration_s)
        if self.daemon.stats.interrupted:
            raise KeyboardInterrupt

    def run(self, duration_s: float, *, keep: bool) -> np.ndarray:
        """Run the daemon; returns the (ticks, 3) truth velocities of this stretch if `keep`."""
        if self.truth is None:
            if keep:
                raise ValueError("DaemonSession(watch_truth=False) keeps no velocities")
            self.advance(duration_s)
            return np.zeros((0, 3))
        self.truth.take()
        self.advance(duration_s)
        samples = self.truth.take()
        if not keep:
            return np.zeros((0, 3))
        return np.array([[*m.base_lin_vel_body[:2], m.base_ang_vel_body[2]] for m in samples]).reshape(-1, 3)

    def result(self, command: Sequence[float], velocity: np.ndarray) -> TrialResult:
        s = self.daemon.stats
        return TrialResult(fell=s.fell, fall_time_s=s.fall_time_s, command=tuple(float(c) for c in command),
                           velocity=velocity, tripped=self.daemon.trip_rule)


def _start(session: DaemonSession, command: Sequence[float]) -> None:
    """Stand ramp, then walk with `command` from the first walk tick."""
    session.twist(command)
    session.run(session.cfg.robot.stand.ramp_s + session.cfg.daemon.control_period_s, keep=False)


def command_trial(cfg: RunConfig, command: Sequence[float], duration_s: float, settle_s: float,
                  seed: int = 0) -> TrialResult:
    """Walk with one command for settle_s + duration_s; velocities of the last duration_s."""
    with DaemonSession(cfg, seed) as s:
        _start(s, command)
        s.run(settle_s, keep=False)
        velocity = s.run(duration_s, keep=True)
        return s.result(command, velocity)


def push_trial(cfg: RunConfig, command: Sequence[float], forces: np.ndarray, period_s: float, settle_s: float,
               seed: int = 0) -> TrialResult:
    """Walk `settle_s`, then hold each force of `forces` (k, 3) for `period_s` in turn (see `push_forces`)."""
    with DaemonSession(cfg, seed) as s:
        _start(s, command)
        s.run(settle_s, keep=False)
        parts = []
        for force in forces:
            s.push(force)
            parts.append(s.run(period_s, keep=True))
            if s.daemon.stats.fell:
                break
        s.push(np.zeros(3))
        return s.result(command, np.concatenate(parts))


def tracking_grid(cfg: RunConfig, lin_vel_y_max: float = 0.5) -> list[tuple[float, float, float]]:
    """Commands over the policy's ranges: x and yaw at 5 and 3 levels, y at 3 levels within ±lin_vel_y_max."""
    return command_grid(command_ranges(cfg), lin_vel_y_max)


def command_grid(ranges: dict[str, tuple[float, float]],
                 lin_vel_y_max: float = 0.5) -> list[tuple[float, float, float]]:
    """`tracking_grid` over given command ranges (lin_vel_x, lin_vel_y, ang_vel_z)."""
    xs = np.linspace(*ranges["lin_vel_x"], 5)
    y_lo, y_hi = max(ranges["lin_vel_y"][0], -lin_vel_y_max), min(ranges["lin_vel_y"][1], lin_vel_y_max)
    ys = np.linspace(y_lo, y_hi, 3)
    ws = np.linspace(*ranges["ang_vel_z"], 3)
    return [(float(x), float(y), float(w)) for x, y, w in itertools.product(xs, ys, ws)]


def command_ranges(cfg: RunConfig) -> dict[str, tuple[float, float]]:
    """The command ranges of the run's policy contract (the contract only; the network is not loaded)."""
    if cfg.policy_path is None:
        raise ConfigError("eval-policy needs a policy: give --policy or set [daemon] policy")
    return dict(load_contract(cfg.policy_path, cfg.robot.joint_names, cfg.daemon.control_period_s).command_ranges)


def check_command(cfg: RunConfig, command: Sequence[float], flag: str) -> None:
    """A command from the command line that the daemon would clamp to the policy's command ranges is refused: the
    run would silently walk another command than the one asked for."""
    ranges = command_ranges(cfg)
    for key, value in zip(("lin_vel_x", "lin_vel_y", "ang_vel_z"), command, strict=True):
        low, high = ranges[key]
        if not low - 1e-9 <= value <= high + 1e-9:
            raise ConfigError(f"{flag} {key} {value:g}: outside the policy's command range [{low:g}, {high:g}] "
                              f"({cfg.policy_path}); the daemon would clamp it")


def push_forces(kind: str, rng: np.random.Generator, max_force_n: float, duration_s: float,
                period_s: float) -> tuple[np.ndarray, float]:
    """(k, 3) horizontal forces of one trial and the time each is held."""
    count, hold = (1, duration_s) if kind == "constant" else (math.ceil(duration_s / period_s), period_s)
    heading = rng.uniform(-math.pi, math.pi, count)
    magnitude = rng.uniform(0.0, max_force_n, count)
    return np.stack([np.cos(heading) * magnitude, np.sin(heading) * magnitude, np.zeros(count)], axis=1), hold


@dataclass(frozen=True, slots=True)
class EvalSettings:
    walk_command: tuple[float, float, float] = (0.4, 0.0, 0.0)
    walk_duration_s: float = 60.0
    settle_s: float = 2.0                  # after the walk starts, before velocities count
    tracking_duration_s: float = 5.0       # measured, per command
    push_trials: int = 200                 # per kind
    push_duration_s: float = 10.0
    push_period_s: float = 2.0             # "periodic": 0.5 Hz
    push_command_max: tuple[float, float, float] = (0.5, 0.5, 0.5)  # the paper's command space, m/s m/s rad/s
    seed: int = 0
    # (kind, index) pairs: run only these trials of the push suite, each exactly as the full suite runs it (the
    # same command, forces and sim seed), e.g. to look again at a fall; empty runs every trial
    push_only: tuple[tuple[str, int], ...] = ()

    def __post_init__(self) -> None:
        if bad := [f"{k}:{i}" for k, i in self.push_only if k not in PUSH_KINDS or not 0 <= i < self.push_trials]:
            raise ConfigError(f"push trials {', '.join(bad)}: expected KIND:N with KIND in {', '.join(PUSH_KINDS)} "
                              f"and N in 0..{self.push_trials - 1}")


def _map(jobs: int, fn: Any, tasks: list[tuple]) -> list[Any]:
    if jobs <= 1:
        return [fn(*t) for t in tasks]
    # spawn: a fresh interpreter per worker, nothing of this process's torch or MuJoCo threads inherited. Leaving the
    # pool terminates its workers, so an interrupt (or a trial's error) does not wait for the trials still queued.
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        return pool.starmap(fn, tasks, chunksize=max(1, len(tasks) // (8 * jobs)))


def evaluate_walk(cfg: RunConfig, s: EvalSettings) -> dict[str, Any]:
    r = command_trial(cfg, s.walk_command, s.walk_duration_s, s.settle_s, seed=s.seed)
    mean = r.velocity.mean(axis=0) if len(r.velocity) else np.full(3, math.nan)
    return {"command": list(s.walk_command), "duration_s": s.walk_duration_s, "fell": r.fell,
            "fall_time_s": r.fall_time_s, "tripped": r.tripped, "mean_velocity": mean.tolist(),
            "speed_error": float(abs(mean[0] - s.walk_command[0]))}


def evaluate_tracking(cfg: RunConfig, s: EvalSettings, jobs: int = 1) -> dict[str, Any]:
    grid = tracking_grid(cfg)
    tasks = [(cfg, c, s.tracking_duration_s, s.settle_s, s.seed + i) for i, c in enumerate(grid)]
    results: list[TrialResult] = _map(jobs, command_trial, tasks)
    rows, lin_sq, yaw_sq = [], [], []
    for r in results:
        err = r.velocity - np.array(r.command)
        lin_sq.append(np.sum(err[:, :2] ** 2, axis=1))
        yaw_sq.append(err[:, 2] ** 2)
        rows.append({"command": list(r.command), "fell": r.fell, "mean_velocity": r.velocity.mean(axis=0).tolist(),
                     "rmse_lin": float(np.sqrt(lin_sq[-1].mean())), "rmse_yaw": float(np.sqrt(yaw_sq[-1].mean()))})
    return {"commands": len(grid), "falls": sum(r.fell for r in results),
            "rmse_lin": float(np.sqrt(np.concatenate(lin_sq).mean())),
            "rmse_yaw": float(np.sqrt(np.concatenate(yaw_sq).mean())),
            "worst_lin": max(rows, key=lambda r: r["rmse_lin"]), "worst_yaw": max(rows, key=lambda r: r["rmse_yaw"]),
            "per_command": rows}


def evaluate_pushes(cfg: RunConfig, s: EvalSettings, kind: str, jobs: int = 1) -> dict[str, Any]:
    rng = np.random.default_rng([s.seed, PUSH_KINDS.index(kind)])
    tasks = []
    for i in range(s.push_trials):
        command = rng.uniform(-1.0, 1.0, 3) * np.array(s.push_command_max)
        forces, hold = push_forces(kind, rng, cfg.robot.max_push_force_n, s.push_duration_s, s.push_period_s)
        tasks.append((cfg, tuple(command), forces, hold, s.settle_s, s.seed + 1000 + i))
    # every trial is drawn above, so a chosen one gets the draws it has in the full suite
    ids = [i for i in range(len(tasks)) if not s.push_only or (kind, i) in s.push_only]
    results: list[TrialResult] = _map(jobs, push_trial, [tasks[i] for i in ids])
    falls = [{"trial": i, "command": list(r.command), "force_n": tasks[i][2].tolist(), "fall_time_s": r.fall_time_s}
             for i, r in zip(ids, results, strict=True) if r.fell]
    out = {"kind": kind, "trials": len(results), "trial_s": s.push_duration_s, "max_force_n":
           cfg.robot.max_push_force_n, "falls": len(falls), "fallen": falls if s.push_only else falls[:10],
           "tripped": sum(bool(r.tripped) for r in results)}
    if s.push_only:
        out["only"] = ids
    return out


def evaluate(cfg: RunConfig, suites: Sequence[str], settings: EvalSettings, jobs: int = 1) -> dict[str, Any]:
    """Run the named suites ("walk", "tracking", "push"); returns their results by name."""
    out: dict[str, Any] = {"config": str(cfg.path), "robot": cfg.robot.name, "policy": str(cfg.policy_path),
                           "settings": dataclasses.asdict(settings)}
    if "walk" in suites:
        out["walk"] = evaluate_walk(cfg, settings)
    if "tracking" in suites:
        out["tracking"] = evaluate_tracking(cfg, settings, jobs)
    if "push" in suites:
        chosen = {kind for kind, _ in settings.push_only} or set(PUSH_KINDS)
        out["push"] = {kind: evaluate_pushes(cfg, settings, kind, jobs) for kind in PUSH_KINDS if kind in chosen}
    return out
