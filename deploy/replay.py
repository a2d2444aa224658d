"""`locokit replay`: a logged run again in simulation, the simulated twin of what was logged.

From the log: its run config (the logged path, or `--config`), seed, estimator, watchdog setting,
start-up mode and twist, the policy (refused if the file's SHA-256 differs from the logged one),
the robot's joint angles at the first logged sensor frame (the twin starts from that pose), and
every operator input and attack as it arrived: `twist`, `mode`, `operator`, `heartbeat`,
`perturbation`, `attack`. Each input goes back on the in-process bus before the lockstep tick at
its log time, as it reached the daemon before that tick in the original run. The replay writes a
new log; `locokit compare LOG REPLAY` then measures sim against what was logged.

The base starts at the robot file's spawn height, upright: a logged base pose is not restored.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
from mcap.records import Channel, Metadata

from bus import topics
from bus.errors import ConfigError
from deploy.config import SIM_BRIDGES, RunConfig, load_run_config
from deploy.daemon import Daemon
from deploy.mcap_log import McapRecorder
from deploy.mcap_scan import McapScan, RawMessage
from deploy.runner import log_metadata
from deploy.stack import build_stack

INPUT_TOPICS = ("twist", "mode", "operator", "heartbeat", "perturbation", "attack")


@dataclasses.dataclass(frozen=True, slots=True)
class LoggedRun:
    metadata: dict[str, Any]
    inputs: list[tuple[float, str, bytes]]     # (log time s, bus key, payload), in log order
    first_q: dict[str, float]                  # joint angles of the first sensor frame, by name
    end_s: float                               # log time of the last status


def read_logged_run(path: Path) -> LoggedRun:
    scan = McapScan(path)
    channels: dict[int, str] = {}
    metadata: dict[str, Any] = {}
    inputs: list[tuple[float, str, bytes]] = []
    first_q: dict[str, float] = {}
    end_s = 0.0
    for rec in scan.records():
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
        elif isinstance(rec, Metadata) and rec.name == "locokit":
            metadata = {k: orjson.loads(v) for k, v in rec.metadata.items()}
        elif isinstance(rec, RawMessage):
            key = channels.get(rec.channel_id, "")
            try:
                _, topic = topics.split_key(key)
            except ConfigError:
                continue
            if topic in INPUT_TOPICS:
                inputs.append((rec.log_time * 1e-9, key, bytes(rec.data)))
            elif topic == "sensors" and not first_q:
                frame = orjson.loads(bytes(rec.data))
                first_q = dict(zip(frame["joint_names"], frame["q"], strict=True))
            elif topic == "status":
                end_s = rec.log_time * 1e-9
    if not metadata:
        raise ConfigError(f"{path}: no locokit metadata record: expected a log from `locokit run --log`")
    return LoggedRun(metadata, inputs, first_q, end_s)


def replay_config(logged: LoggedRun, path: Path, config: Path | None) -> RunConfig:
    md = logged.metadata
    source = config or (Path(md["config_path"]) if md.get("config_path") else None)
    if source is None or not source.is_file():
        raise ConfigError(f"{path}: the logged run config {source} is not here: give --config")
    cfg = load_run_config(source, policy=md.get("policy") or None, estimator=md.get("estimator"),
                          watchdog=md.get("watchdog"))
    if cfg.bridge.kind not in SIM_BRIDGES:
        raise ConfigError(f"{source}: replay runs in simulation; its bridge is {cfg.bridge.kind!r}")
    if cfg.robot_id != md.get("robot_id", cfg.robot_id):
        raise ConfigError(f"{source}: robot_id {cfg.robot_id!r}, but the log is of {md['robot_id']!r}")
    logged_hash = md.get("policy_sha256", "")
    if cfg.policy_path is not None and logged_hash:
        got = hashlib.sha256(cfg.policy_path.read_bytes()).hexdigest()
        if got != logged_hash:
            raise ConfigError(f"{cfg.policy_path}: SHA-256 {got[:12]}…, but the logged run's policy was "
                              f"{logged_hash[:12]}…: replay needs the same policy")
    return cfg


def replay(log: Path | str, out: Path | str, *, config: Path | str | None = None,
           seed: int | None = None) -> dict[str, Any]:
    """Re-run `log` in lockstep simulation, writing a new log to `out`; returns the run summary."""
    log, out = Path(log), Path(out)
    if log.resolve() == out.resolve():
        raise ConfigError(f"replay: the new log must not overwrite the logged one ({log})")
    logged = read_logged_run(log)
    cfg = replay_config(logged, log, Path(config) if config else None)
    md = logged.metadata
    seed = md.get("seed", 0) if seed is None else seed
    missing = [j for j in cfg.robot.joint_names if j not in logged.first_q]
    start_pose = None if missing else {j: logged.first_q[j] for j in cfg.robot.joint_names}
    stack = build_stack(cfg, lockstep=True, seed=seed, initial_joint_angles=start_pose)
    recorder = None
    try:
        daemon = Daemon(cfg, stack, target_mode=md.get("mode", "stand"), twist=tuple(md.get("twist", (0, 0, 0))))
        stack.record_ticks = True
        recorder = McapRecorder(out, transport=stack.transport, robot_id=cfg.robot_id, now=stack.clock.now,
                                metadata=log_metadata(cfg, seed=seed, lockstep=True, mode=daemon.target_mode,
                                                      twist=tuple(float(v) for v in daemon.twist), replay_of=str(log)),
                                base_frame=cfg.robot.model.base_link)
        stack.clock.on_advance(_injector(stack.transport, logged.inputs))
        # One tick more than the log's last status: ticks run at 0, T, 2T, ... up to the last one logged.
        summary = daemon.run(logged.end_s + cfg.daemon.control_period_s)
    finally:
        if recorder is not None:
            recorder.close()
        stack.close()
    summary.update(log=str(out), replay_of=str(log), inputs=len(logged.inputs), seed=seed, robot=cfg.robot.name,
                   lockstep=True, config=str(cfg.path), log_messages=recorder.messages if recorder else 0,
                   start_pose="logged" if start_pose else "default", final_mode=daemon.mode)
    return summary


def _injector(transport, inputs: list[tuple[float, str, bytes]]) -> Callable[[float], None]:
    """A clock listener: before the tick at `t`, put back every input logged before `t`.

    Strictly before: an input logged at a tick's own time came after that tick read its inboxes
    (in lockstep the sender publishes between ticks), so it was the next tick's.
    """
    pending = iter(inputs)
    upcoming = next(pending, None)

    def inject(t: float) -> None:
        nonlocal upcoming
        while upcoming is not None and upcoming[0] < t - 1e-9:
            transport.publish_payload(upcoming[1], upcoming[2])
            upcoming = next(pending, None)

    return inject
