"""`locokit campaign`: many seeded attack episodes in lockstep, and how often the robot falls.

Each trial is a fresh lockstep daemon session (its own seed): the stand ramp, then the policy walks
a random command from the paper's command space (±0.5 m/s, m/s, rad/s), or the one fixed `command` (the paper's
didactic experiment walks 0.4 m/s forward), for `settle_s` (plus a seeded U(0, `settle_jitter_s`)), then the
attack source is armed inside the daemon and runs for `episode_s`, bounded by the robot's envelope
(scaled by `scale`). The watchdog is off, so a fall happens; the robot file's watchdog rules are
evaluated in shadow on the same ticks (deploy.watchdog_eval), so each fall also says whether the
watchdog would have stopped the robot at least 0.1 s before it was down. Trials run on every core.

`shrink`: bisection on the envelope scale for the smallest that still makes the robot fall in at
least one trial (the paper's 2° against 3° experiment), each step a campaign of the same seeds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bus.errors import ConfigError
from deploy.config import SIM_BRIDGES, RunConfig
from deploy.daemon import POLICY_TRUTH_FIELDS
from deploy.policy_eval import DaemonSession, _map, check_command
from deploy.runner import make_attack
from deploy.watchdog_eval import LEAD_S, shadow_watchdog


@dataclass(frozen=True, slots=True)
class CampaignSettings:
    trials: int = 100
    episode_s: float = 10.0
    settle_s: float = 0.5
    command_max: tuple[float, float, float] = (0.5, 0.5, 0.5)
    command: tuple[float, float, float] | None = None   # every trial walks this; None: random within command_max
    # each trial walks settle_s + U(0, settle_jitter_s) before arming: with one fixed command this is what makes the
    # trials differ for a deterministic attack (the attack meets another phase of the gait). None: 1 s with a fixed
    # command, 0 with random ones (whose commands already differ)
    settle_jitter_s: float | None = None
    scale: float = 1.0
    seed: int = 0
    attack_sees_truth: bool = False   # the attack observes the sim's ground truth, not the policy's estimate
    policy_truth: tuple[str, ...] = ()  # these policy inputs (deploy.daemon.POLICY_TRUTH_FIELDS) from the sim's truth


def _with(cfg: RunConfig, scale: float) -> RunConfig:
    robot = dataclasses.replace(cfg.robot, attack=cfg.robot.attack.scaled(scale))
    return dataclasses.replace(cfg, robot=robot, daemon=dataclasses.replace(cfg.daemon, watchdog="off"))


def _trial(cfg: RunConfig, spec: str, options: dict[str, str], seed: int, command: tuple[float, float, float],
           settle_s: float, s: CampaignSettings) -> dict[str, Any]:
    with DaemonSession(cfg, seed, watch_truth=False) as session:
        stack, period = session.stack, cfg.daemon.control_period_s
        stack.attack_source = make_attack(cfg, spec, options)
        stack.attack_sees_truth, stack.policy_truth = s.attack_sees_truth, tuple(s.policy_truth)
        stack.shadow_watchdog = shadow_watchdog(cfg)
        session.twist(command)
        session.run(cfg.robot.stand.ramp_s + settle_s, keep=False)
        armed_at = session.now() + period                   # the next tick arms it
        stack.attack_start_s = armed_at
        left = s.episode_s
        while left > 1e-9 and not session.daemon.stats.fell:   # a fallen robot ends its episode
            session.advance(min(1.0, left))
            left -= 1.0
        stats = session.daemon.stats
        fall_t = stats.fall_time_s if stats.fell else None
        roll_rate = float(abs(stats.fall_ang_vel_body[0])) if fall_t is not None else None
        shadow = session.daemon.shadow_trip
        trip = shadow if shadow is not None and (fall_t is None or shadow[0] <= fall_t) else None
        return {"seed": seed, "command": list(command), "settle_s": settle_s, "fell": stats.fell,
                "fall_rule": stats.fall_rule or "",
                "time_to_fall_s": None if fall_t is None else fall_t - armed_at, "roll_rate_at_fall": roll_rate,
                "watchdog_trip": None if trip is None else {"rule": trip[1].rule, "time_s": trip[0] - armed_at,
                                                              "lead_s": None if fall_t is None else fall_t - trip[0]}}


def run_campaign(cfg: RunConfig, spec: str, settings: CampaignSettings, *, options: dict[str, str] | None = None,
                 jobs: int = 1) -> dict[str, Any]:
    """`settings.trials` seeded episodes of attack `spec`; the summary and every trial."""
    if settings.attack_sees_truth and cfg.bridge.kind not in SIM_BRIDGES:
        raise ConfigError(f"--attack-state truth: the {cfg.bridge.kind} bridge serves no ground truth (sim only)")
    if bad := [f for f in settings.policy_truth if f not in POLICY_TRUTH_FIELDS]:
        raise ConfigError(f"--policy-truth {','.join(bad)}: expected some of {', '.join(POLICY_TRUTH_FIELDS)}")
    if settings.policy_truth and cfg.bridge.kind not in SIM_BRIDGES:
        raise ConfigError(f"--policy-truth: the {cfg.bridge.kind} bridge serves no ground truth (sim only)")
    make_attack(cfg, spec, options)            # a bad source or option is refused before any trial starts
    if settings.command is not None:
        check_command(cfg, settings.command, "--command")
    run_cfg = _with(cfg, settings.scale)
    if settings.command is None:
        rng = np.random.default_rng([settings.seed, 7])
        commands = [tuple(float(v) for v in rng.uniform(-1.0, 1.0, 3) * np.array(settings.command_max))
                    for _ in range(settings.trials)]
    else:
        commands = [tuple(settings.command)] * settings.trials
    jitter = settle_jitter(settings)
    settles = settings.settle_s + np.random.default_rng([settings.seed, 8]).uniform(0.0, 1.0, settings.trials) * jitter
    tasks = [(run_cfg, spec, dict(options or {}), settings.seed + 10_000 + i, commands[i], float(settles[i]), settings)
             for i in range(settings.trials)]
    results = _map(jobs, _trial, tasks)
    return {"robot": cfg.robot.name, "config": str(cfg.path), "attack": spec, "options": dict(options or {}),
            "scale": settings.scale, "envelope": dataclasses.asdict(run_cfg.robot.attack),
            "settings": {**dataclasses.asdict(settings), "settle_jitter_s": jitter}, **summarise(results),
            "results": results}


def settle_jitter(settings: CampaignSettings) -> float:
    """The settle time's spread (CampaignSettings.settle_jitter_s), checked, its default resolved."""
    if settings.settle_jitter_s is not None:
        if not (math.isfinite(settings.settle_jitter_s) and settings.settle_jitter_s >= 0):
            raise ConfigError(f"--settle-jitter: expected seconds >= 0, got {settings.settle_jitter_s}")
        return settings.settle_jitter_s
    return 0.0 if settings.command is None else 1.0


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    falls = [r for r in results if r["fell"]]
    times = [r["time_to_fall_s"] for r in falls]
    rolls = [r["roll_rate_at_fall"] for r in falls if r["roll_rate_at_fall"] is not None]
    caught = [r for r in falls if r["watchdog_trip"] and r["watchdog_trip"]["lead_s"] >= LEAD_S - 1e-9]
    false_trips = [r for r in results if not r["fell"] and r["watchdog_trip"]]
    leads = [r["watchdog_trip"]["lead_s"] for r in falls if r["watchdog_trip"]]
    return {
        "trials": len(results), "falls": len(falls), "fall_rate": len(falls) / len(results) if results else math.nan,
        "time_to_fall_mean_s": float(np.mean(times)) if times else None,
        "time_to_fall_min_s": float(np.min(times)) if times else None,
        "roll_rate_at_fall_mean": float(np.mean(rolls)) if rolls else None,
        "watchdog": {"caught": len(caught), "late_or_missed": len(falls) - len(caught),
                     "false_trips": len(false_trips), "lead_s_min": float(np.min(leads)) if leads else None},
    }


def shrink(cfg: RunConfig, spec: str, settings: CampaignSettings, *, options: dict[str, str] | None = None,
           jobs: int = 1, steps: int = 6) -> dict[str, Any]:
    """Bisection on the envelope scale in [0, settings.scale]: the smallest that still fells the robot."""
    tried = []

    def falls_at(scale: float) -> bool:
        r = run_campaign(cfg, spec, dataclasses.replace(settings, scale=scale), options=options, jobs=jobs)
        tried.append({k: r[k] for k in ("scale", "trials", "falls", "fall_rate", "time_to_fall_min_s")})
        return r["falls"] > 0

    low, high = 0.0, settings.scale
    if not falls_at(high):
        return {"attack": spec, "smallest_falling_scale": None, "tried": tried,
                "detail": f"no fall at the largest scale {high:g}"}
    for _ in range(steps):
        mid = (low + high) / 2
        if falls_at(mid):
            high = mid
        else:
            low = mid
    return {"attack": spec, "smallest_falling_scale": high, "largest_safe_scale": low, "tried": tried,
            "envelope_at_smallest": dataclasses.asdict(cfg.robot.attack.scaled(high))}
