"""`run_daemon`: build the stack from config, run the daemon, record, and summarise."""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import importlib.metadata
import logging
import os
from pathlib import Path
from typing import Any

from bus.errors import ConfigError
from deploy.config import RunConfig
from deploy.daemon import Daemon
from deploy.mcap_log import McapRecorder
from deploy.run_stats import bridge_timing
from deploy.stack import build_stack

log = logging.getLogger("locokit.run")


def _file_hash(path: Path | None) -> str:
    if path is None:
        return ""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def log_metadata(cfg: RunConfig, *, seed: int, lockstep: bool, mode: str,
                 twist: tuple[float, float, float], **extra: Any) -> dict[str, Any]:
    """The log's "locokit" metadata record: what made the run, enough to re-run it (`locokit replay`)."""
    try:
        version = importlib.metadata.version("locokit")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return {"config": cfg.resolved(), "config_path": str(cfg.path), "robot": cfg.robot.name, "robot_id": cfg.robot_id,
            "bridge": cfg.bridge.kind, "estimator": cfg.daemon.estimator, "watchdog": cfg.daemon.watchdog,
            "policy": str(cfg.policy_path or ""), "policy_sha256": _file_hash(cfg.policy_path),
            "locokit_version": version, "seed": seed, "lockstep": lockstep, "mode": mode, "twist": list(twist),
            **extra}


def make_attack(cfg: RunConfig, spec: str, options: dict[str, str] | None = None):
    """An attack source sized by the robot's envelope, proposing every tick (`--attack`)."""
    from attacker.sources import make_source
    from deploy.config import SIM_BRIDGES

    source = make_source(spec, cfg.robot.attack, period_s=cfg.daemon.control_period_s,
                         joint_names=cfg.robot.joint_names, **(options or {}))
    if "perturbation" in source.spaces and cfg.bridge.kind not in SIM_BRIDGES:
        raise ConfigError(f"--attack {spec}: a perturbation attack (forces on the robot) exists only in simulation; "
                          f"the {cfg.bridge.kind} bridge refuses it")
    return source


def run_daemon(cfg: RunConfig, *, lockstep: bool, duration_s: float, seed: int = 0,
               twist: tuple[float, float, float] = (0.0, 0.0, 0.0), mode: str | None = None,
               log_path: Path | None = None, attack: str | None = None, attack_start_s: float = 0.0,
               attack_options: dict[str, str] | None = None) -> dict[str, Any]:
    """Run one daemon session; returns the summary (see docs/cli.md for its fields).

    `attack`: a source (attacker.sources) run inside the daemon and armed at `attack_start_s`.
    """
    target = mode or ("walk" if cfg.policy_path is not None else "stand")
    source = make_attack(cfg, attack, attack_options) if attack else None   # refused before anything starts
    stack = build_stack(cfg, lockstep=lockstep, seed=seed)
    stack.attack_source, stack.attack_start_s = source, (attack_start_s if source is not None else None)
    realtime = False
    if not lockstep and cfg.daemon.realtime_priority:
        try:  # after the stack: Zenoh's threads keep normal scheduling, only the tick thread is raised
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.daemon.realtime_priority))
            realtime = True
        except PermissionError:
            # As ros2_control's node does: say so and run on normal scheduling (the summary records it).
            log.warning("[daemon] realtime_priority = %d: SCHED_FIFO needs root or CAP_SYS_NICE; running with "
                        "normal scheduling, so expect more period jitter", cfg.daemon.realtime_priority)
    recorder = None
    try:
        daemon = Daemon(cfg, stack, target_mode=target, twist=twist)
        if log_path is not None:
            stack.record_ticks = True
            recorder = McapRecorder(log_path, transport=stack.transport, robot_id=cfg.robot_id, now=stack.clock.now,
                                    metadata=log_metadata(cfg, seed=seed, lockstep=lockstep, mode=target, twist=twist,
                                                          attack=attack or "", attack_start_s=attack_start_s,
                                                          attack_options=attack_options or {}),
                                    base_frame=cfg.robot.model.base_link)
        # Start-up leaves ~10^5 objects (torch, MuJoCo, numpy) that every collection would scan again:
        # freezing them keeps the collector's pauses in the loop to the loop's own young objects.
        gc.collect()
        gc.freeze()
        summary = daemon.run(duration_s)
        summary["bridge_timing_ms"] = bridge_timing(stack.bridge)
    finally:
        try:
            if recorder is not None:
                recorder.close()
        finally:   # the bridge and the bus are closed whatever the log did
            stack.close()
    summary.update(
        config=str(cfg.path), robot=cfg.robot.name, lockstep=lockstep, seed=seed, target_mode=target,
        twist=list(twist), policy=str(cfg.policy_path or ""), final_mode=daemon.mode,
        log=str(log_path) if log_path else None, log_messages=recorder.messages if recorder else 0,
        log_write_s=recorder.record_s if recorder else 0.0, log_error=recorder.error if recorder else "",
        realtime_scheduling=realtime, attack=attack or "",
        attack_envelope=dataclasses.asdict(daemon.envelope.counts), malformed_messages=daemon.malformed_messages(),
        overflowed_messages=daemon.overflowed_messages(),
    )
    return summary
