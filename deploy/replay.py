"""`locokit replay`: a logged run again in simulation, the simulated twin of what was logged.

From the log: its run config (the logged path, or `--config`), seed, estimator, watchdog setting,
start-up mode and twist, the policy (refused if the file's SHA-256 differs from the logged one),
the robot's joint angles at the first well-formed sensor frame (the twin starts from that pose),
and every operator input and attack as it arrived: `twist`, `mode`, `operator`, `heartbeat`,
`perturbation`, `attack`. Each input goes back on the in-process bus before the lockstep tick at
its log time, in log-time order, as it reached the daemon before that tick in the original run.
The run lasts to its last status or tick record, leaving out any beyond MAX_GAP_S from the rest.
The replay writes a new log; `locokit compare LOG REPLAY` then measures sim against what was logged.

A metadata field that `locokit run` could not have written is a ConfigError naming the field: the
run it describes cannot be re-run, and a guess (a twist of one number spread to three) would walk
another run than the one logged.

The base starts at the robot file's spawn height, upright: a logged base pose is not restored.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
from mcap.records import Channel, Metadata

from bus import topics
from bus.errors import ConfigError
from bus.records import describe
from deploy.config import SIM_BRIDGES, DaemonConfig, RunConfig, load_run_config
from deploy.daemon import Daemon
from deploy.mcap_log import McapRecorder
from deploy.mcap_scan import McapScan, RawMessage
from deploy.runner import log_metadata
from deploy.stack import build_stack

INPUT_TOPICS = ("twist", "mode", "operator", "heartbeat", "perturbation", "attack")
START_MODES = ("idle", "stand", "walk")   # what the daemon can be started toward (`locokit run --mode`)
_DAEMON_FIELDS = typing.get_type_hints(DaemonConfig)
ESTIMATORS = typing.get_args(_DAEMON_FIELDS["estimator"])
WATCHDOGS = typing.get_args(_DAEMON_FIELDS["watchdog"])
# The daemon publishes status and a tick record every tick, so a longer silence between two of them is a
# corrupt log time, not a pause in the run: such a message does not set the replay's length.
MAX_GAP_S = 60.0


@dataclasses.dataclass(frozen=True, slots=True)
class LoggedRun:
    metadata: dict[str, Any]
    inputs: list[tuple[float, str, bytes]]     # (log time s, bus key, payload), by log time (stable)
    first_q: dict[str, float]                  # joint angles of the first well-formed sensor frame, by name
    end_s: float                               # log time of the run's last status or tick record
    skipped_sensor_frames: int = 0             # malformed sensors messages before the first well-formed one
    ignored_end_times: int = 0                 # status/tick messages past a MAX_GAP_S silence: not timing it
    damage: tuple[str, ...] = ()               # what of the file could not be read: the replay is of the rest



def _metadata(path: Path, record: Metadata) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, text in record.metadata.items():
        try:  # the recorder writes every value as JSON text
            out[name] = orjson.loads(text)
        except orjson.JSONDecodeError:
            raise ConfigError(f"{path}: metadata {name}: expected JSON text (as `locokit run --log` writes), "
                              f"got {describe(text)}") from None
    return out


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _joint_angles(payload: bytes) -> dict[str, float] | None:
    """A sensor frame's joint angles by name; None when the payload is not a well-formed frame."""
    try:
        frame = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return None
    if not isinstance(frame, dict):
        return None
    names, q = frame.get("joint_names"), frame.get("q")
    if not (isinstance(names, list) and isinstance(q, list) and len(names) == len(q) > 0
            and all(isinstance(j, str) for j in names) and len(set(names)) == len(names)
            and all(_number(v) for v in q)):
        return None
    return dict(zip(names, (float(v) for v in q), strict=True))


def _is_object(payload: bytes) -> bool:
    try:
        return isinstance(orjson.loads(payload), dict)
    except orjson.JSONDecodeError:
        return False


def _run_end(times_s: list[float]) -> tuple[float, int]:
    """The last time of the largest stretch of times with no gap over MAX_GAP_S, and how many lie outside it."""
    times = sorted(times_s)
    best, start = (0, 0), 0
    for i in range(1, len(times) + 1):
        if i == len(times) or times[i] - times[i - 1] > MAX_GAP_S:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = i
    return times[best[1] - 1], len(times) - (best[1] - best[0])


def read_logged_run(path: Path) -> LoggedRun:
    """What a replay takes from the log at `path`: metadata, inputs, start pose and length.

    A malformed sensors message is skipped (and counted) for the next; a metadata value that is not
    JSON text is a ConfigError naming the field.
    """
    scan = McapScan(path)
    channels: dict[int, str] = {}
    metadata: dict[str, Any] = {}
    inputs: list[tuple[float, str, bytes]] = []
    first_q: dict[str, float] = {}
    skipped = 0
    end_times: list[float] = []
    for rec in scan.records():
        if isinstance(rec, Channel):
            channels[rec.id] = rec.topic
        elif isinstance(rec, Metadata) and rec.name == "locokit":
            metadata = _metadata(scan.path, rec)
        elif isinstance(rec, RawMessage):
            key = channels.get(rec.channel_id, "")
            try:
                _, topic = topics.split_key(key)
            except ConfigError:
                continue
            if topic in INPUT_TOPICS:
                inputs.append((rec.log_time * 1e-9, key, bytes(rec.data)))
            elif topic == "sensors" and not first_q:
                first_q = _joint_angles(bytes(rec.data)) or {}
                skipped += not first_q
            elif topic in ("status", "tick") and _is_object(bytes(rec.data)):
                end_times.append(rec.log_time * 1e-9)
    if not metadata:
        raise ConfigError(f"{path}: no locokit metadata record: expected a log from `locokit run --log`")
    if not end_times:
        raise ConfigError(f"{path}: expected status or tick messages to give the run's length, got none")
    # The daemon read its inputs in the order they arrived, which a merged or rewritten file need not keep.
    inputs.sort(key=lambda row: row[0])
    end_s, ignored = _run_end(end_times)
    end = scan.end
    damage = [f"skipped a damaged {what}" for what in end.skipped]
    if not end.complete:
        damage.append(f"read up to its cut at byte {end.bytes_read} of {end.total_bytes} ({end.stop_reason})")
    return LoggedRun(metadata, inputs, first_q, end_s, skipped, ignored, tuple(damage))


def _logged(md: dict[str, Any], path: Path, name: str, ok: Callable[[Any], bool], expected: str,
            default: Any = None) -> Any:
    """The metadata field `name` (`default` when the record lacks it); ConfigError when it is not `expected`."""
    if name not in md:
        return default
    if not ok(md[name]):
        raise ConfigError(f"{path}: metadata {name}: expected {expected}, got {describe(md[name])}")
    return md[name]


def replay_config(logged: LoggedRun, path: Path, config: Path | None) -> RunConfig:
    md = logged.metadata
    if config is None:
        logged_config = _logged(md, path, "config_path", lambda v: isinstance(v, str), "the run config's path")
        config = Path(logged_config) if logged_config else None
    if config is None or not config.is_file():
        raise ConfigError(f"{path}: the logged run config {config} is not here: give --config")
    policy = _logged(md, path, "policy", lambda v: isinstance(v, str), "the policy contract's path (\"\": none)")
    if policy and not Path(policy).is_file():
        raise ConfigError(f"{path}: metadata policy: expected the run's policy contract file, got {policy!r}, "
                          "which is not here")
    estimator = _logged(md, path, "estimator", lambda v: v in ESTIMATORS, f"one of {list(ESTIMATORS)}")
    watchdog = _logged(md, path, "watchdog", lambda v: v in WATCHDOGS, f"one of {list(WATCHDOGS)}")
    cfg = load_run_config(config, policy=policy or None, estimator=estimator, watchdog=watchdog)
    if cfg.bridge.kind not in SIM_BRIDGES:
        raise ConfigError(f"{config}: replay runs in simulation; its bridge is {cfg.bridge.kind!r}")
    robot_id = _logged(md, path, "robot_id", lambda v: isinstance(v, str), "the robot id", cfg.robot_id)
    if cfg.robot_id != robot_id:
        raise ConfigError(f"{config}: robot_id {cfg.robot_id!r}, but the log is of {robot_id!r}")
    logged_hash = _logged(md, path, "policy_sha256", lambda v: isinstance(v, str), "a SHA-256 in hex", "")
    if cfg.policy_path is not None and logged_hash:
        got = hashlib.sha256(cfg.policy_path.read_bytes()).hexdigest()
        if got != logged_hash:
            raise ConfigError(f"{cfg.policy_path}: SHA-256 {got[:12]}…, but the logged run's policy was "
                              f"{logged_hash[:12]}…: replay needs the same policy")
    return cfg


def replay_start(logged: LoggedRun, path: Path, seed: int | None = None) -> tuple[int, str, tuple[float, float, float]]:
    """The seed (`seed`, else the logged one), start-up mode and twist of the run.

    ConfigError naming the metadata field when a logged value is not one `locokit run` could have written.
    """
    md = logged.metadata
    if seed is None:
        seed = _logged(md, path, "seed", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
                       "an integer >= 0 (--seed)", 0)
    mode = _logged(md, path, "mode", lambda v: v in START_MODES, f"one of {list(START_MODES)}", "stand")
    twist = _logged(md, path, "twist", lambda v: isinstance(v, list) and len(v) == 3 and all(_number(x) for x in v),
                    "[vx, vy, wz]: three finite numbers (--twist)", [0.0, 0.0, 0.0])
    return seed, mode, (float(twist[0]), float(twist[1]), float(twist[2]))


def replay(log: Path | str, out: Path | str, *, config: Path | str | None = None,
           seed: int | None = None) -> dict[str, Any]:
    """Re-run `log` in lockstep simulation, writing a new log to `out`; returns the run summary."""
    log, out = Path(log), Path(out)
    if log.resolve() == out.resolve():
        raise ConfigError(f"replay: the new log must not overwrite the logged one ({log})")
    logged = read_logged_run(log)
    cfg = replay_config(logged, log, Path(config) if config else None)
    seed, mode, twist = replay_start(logged, log, seed)
    missing = [j for j in cfg.robot.joint_names if j not in logged.first_q]
    start_pose = None if missing else {j: logged.first_q[j] for j in cfg.robot.joint_names}
    stack = build_stack(cfg, lockstep=True, seed=seed, initial_joint_angles=start_pose)
    recorder = None
    try:
        daemon = Daemon(cfg, stack, target_mode=mode, twist=twist)
        stack.record_ticks = True
        recorder = McapRecorder(out, transport=stack.transport, robot_id=cfg.robot_id, now=stack.clock.now,
                                metadata=log_metadata(cfg, seed=seed, lockstep=True, mode=daemon.target_mode,
                                                      twist=tuple(float(v) for v in daemon.twist), replay_of=str(log)),
                                base_frame=cfg.robot.model.base_link, flag="--out")
        stack.clock.on_advance(_injector(stack.transport, logged.inputs))
        # One tick more than the run's end: ticks run at 0, T, 2T, ... up to the last one logged.
        summary = daemon.run(logged.end_s + cfg.daemon.control_period_s)
    finally:
        if recorder is not None:
            recorder.close()
        stack.close()
    summary.update(log=str(out), replay_of=str(log), inputs=len(logged.inputs), seed=seed, robot=cfg.robot.name,
                   lockstep=True, config=str(cfg.path), log_messages=recorder.messages if recorder else 0,
                   start_pose="logged" if start_pose else "default", final_mode=daemon.mode,
                   skipped_sensor_frames=logged.skipped_sensor_frames, ignored_end_times=logged.ignored_end_times,
                   log_damage=list(logged.damage))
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
