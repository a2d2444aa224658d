"""How well the watchdog's thresholds separate falls from hard but recovered motion (lockstep trials).

Every trial runs with the watchdog off, so the robot is free to fall, while a watchdog built from
the robot file's [watchdog] table looks at the same ticks in shadow (the daemon's
`shadow_watchdog`: its motion rules on the estimate and the sensor frame, while walking). Per
trial: did it fall (the daemon's rule: tilt above fall_tilt_deg or trunk contact), when would the
watchdog have tripped, on which rule.

- walk: `walks` sessions of 60 s at mixed commands (a new one every 3 s, estimator_eval's schedule);
- push: the paper's ST1 (constant) and ST2 (periodic, 0.5 Hz) push trials at each scale of the
  robot's max_push_force_n (1x: what it is built to take; 2.5x: to get falls).

Figures: false trips (a trip in a trial that did not fall), falls caught at least `lead_s` before
the robot went down (the earlier of the daemon's fall and trunk contact), the lead times, and the
falls missed or caught late. The trip in the daemon is the same rule on the same values: trials are
deterministic per seed, so a run with the watchdog on is identical up to its trip.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.config import RunConfig
from deploy.estimator_eval import command_schedule
from deploy.policy_eval import PUSH_KINDS, DaemonSession, _map, _start, push_forces
from deploy.stack import make_watchdog

LEAD_S = 0.1          # the bar: the stop at least this long before the robot is down


@dataclass(frozen=True, slots=True)
class WatchdogEvalSettings:
    walks: int = 5
    walk_s: float = 60.0
    walk_segment_s: float = 3.0
    push_trials: int = 40                   # per kind and scale
    push_scales: tuple[float, ...] = (1.0, 2.5)
    push_s: float = 10.0
    push_period_s: float = 2.0
    push_command_max: tuple[float, float, float] = (0.5, 0.5, 0.5)
    settle_s: float = 2.0
    after_fall_s: float = 1.5               # kept running past a fall, to see the trunk touch
    seed: int = 0


def shadow_watchdog(cfg: RunConfig):
    """The robot file's watchdog, to run in shadow in a session whose own watchdog is off."""
    return make_watchdog(dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, watchdog="on")))


def _trial(cfg: RunConfig, seed: int, commands: Sequence[Sequence[float]], segment_s: float,
           forces: np.ndarray | None, settle_s: float, after_fall_s: float) -> dict[str, Any]:
    with DaemonSession(cfg, seed) as s:
        s.stack.shadow_watchdog = shadow_watchdog(cfg)
        _start(s, commands[0])
        if forces is not None:
            s.run(settle_s, keep=False)
        contact = None
        for i in range(max(len(commands), 0 if forces is None else len(forces))):
            if i < len(commands):
                s.twist(commands[i])
            if forces is not None and i < len(forces):
                s.push(forces[i])
            s.advance(segment_s)
            contact = contact or next((m.t for m in s.truth.take() if m.base_contact), None)
            if s.daemon.stats.fell:
                break
        fell = s.daemon.stats.fell
        if fell:
            s.push(np.zeros(3))
            s.advance(after_fall_s)
            contact = contact or next((m.t for m in s.truth.take() if m.base_contact), None)
        down = min(t for t in (s.daemon.stats.fall_time_s, contact) if t is not None) if fell else None
        shadow = s.daemon.shadow_trip
        trip = None
        if shadow is not None and (down is None or shadow[0] <= down):
            trip = (shadow[0], shadow[1].rule, shadow[1].value, shadow[1].threshold, shadow[1].detail)
        return {"seed": seed, "fell": fell, "fall_t": s.daemon.stats.fall_time_s, "contact_t": contact,
                "down_t": down, "trip": trip, "lead_s": (down - trip[0]) if fell and trip is not None else None}


def _trials(cfg: RunConfig, s: WatchdogEvalSettings) -> list[tuple[str, tuple]]:
    off = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, watchdog="off"))
    tasks = [("walk", (off, s.seed + i, command_schedule(cfg, s.walk_s, s.walk_segment_s, s.seed + i),
                       s.walk_segment_s, None, s.settle_s, s.after_fall_s)) for i in range(s.walks)]
    for j, scale in enumerate(s.push_scales):
        for kind in PUSH_KINDS:
            rng = np.random.default_rng([s.seed, j, PUSH_KINDS.index(kind)])
            for i in range(s.push_trials):
                command = tuple(rng.uniform(-1.0, 1.0, 3) * np.array(s.push_command_max))
                forces, hold = push_forces(kind, rng, scale * cfg.robot.max_push_force_n, s.push_s, s.push_period_s)
                seed = s.seed + 1000 * (j + 1) + 100 * PUSH_KINDS.index(kind) + i
                tasks.append((f"push {kind} x{scale:g}", (off, seed, [command], hold, forces, s.settle_s,
                                                          s.after_fall_s)))
    return tasks


def summarise(results: list[dict[str, Any]], lead_s: float = LEAD_S) -> dict[str, Any]:
    falls = [r for r in results if r["fell"]]
    kept = [r for r in results if not r["fell"]]
    false_trips = [r for r in kept if r["trip"] is not None]
    leads = np.array([r["lead_s"] for r in falls if r["lead_s"] is not None])
    caught = [r for r in falls if r["lead_s"] is not None and r["lead_s"] >= lead_s - 1e-9]
    rules: dict[str, int] = {}
    for r in caught:
        rules[r["trip"][1]] = rules.get(r["trip"][1], 0) + 1
    return {
        "trials": len(results), "falls": len(falls), "false_trips": len(false_trips),
        "false_trip_details": [{"group": r["group"], "seed": r["seed"], "t": r["trip"][0], "rule": r["trip"][1],
                                "detail": r["trip"][4]} for r in false_trips],
        "caught": len(caught), "caught_by_rule": rules, "lead_s_min": float(leads.min()) if len(leads) else None,
        "lead_s_median": float(np.median(leads)) if len(leads) else None,
        "late_or_missed": [{"group": r["group"], "seed": r["seed"], "lead_s": r["lead_s"]} for r in falls
                           if r not in caught],
    }


def evaluate_watchdog(cfg: RunConfig, settings: WatchdogEvalSettings, jobs: int = 1) -> dict[str, Any]:
    """Run every trial (watchdog off, shadowed) and summarise, overall and per group."""
    tasks = _trials(cfg, settings)
    results = _map(jobs, _trial, [t for _, t in tasks])
    for (group, _), r in zip(tasks, results, strict=True):
        r["group"] = group
    groups = sorted({g for g, _ in tasks}, key=[g for g, _ in tasks].index)
    return {"robot": cfg.robot.name, "config": str(cfg.path), "watchdog": dataclasses.asdict(cfg.robot.watchdog),
            "settings": dataclasses.asdict(settings), "lead_bar_s": LEAD_S, "overall": summarise(results),
            "groups": {g: summarise([r for r in results if r["group"] == g]) for g in groups},
            "trials": [{k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in r.items()}
                       for r in results]}
