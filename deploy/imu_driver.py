"""`locokit imu-driver`: a serial MIP IMU read by `SerialImu` and published as `ImuSample` on the bus.

The hardware bridge then reads it with `[can.imu] source = "bus"` (hw_bridge/imu_bus.py), so the
serial port can sit in another process or on another host than the daemon. docs/imu.md.

A reading with a NaN or infinite value, or one already stale (its quaternion stopped coming), is
counted and not published: `BusImu` stamps each sample on arrival, so a stale reading sent on would
read as fresh there, and a NaN one is no reading of the device. The bridge sees the IMU go stale.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bus import topics
from bus.errors import ConfigError
from bus.messages import ImuSample
from bus.records import build, load_toml
from hw_bridge.imu_config import ImuConfig, imu_config_from, imu_table
from hw_bridge.imu_mip import MipFrames, SerialImu

# A run with no fresh sample for more than this share of it failed: the daemon was blind for most of it.
MAX_SILENT_FRACTION = 0.5


def driver_settings(path: Path, *, port: str | None = None, baud: int | None = None,
                    ) -> tuple[str, ImuConfig, Any]:
    """(robot_id, the IMU table, the Zenoh session) from a run config. The session is `[bus.imu_driver]`
    if there is one, else a peer that connects to the daemon's listen endpoints (as a console does)."""
    from bus.zenoh_transport import ZenohConfig

    where = str(path)
    doc = load_toml(path, "run config")
    robot_id = doc.get("robot_id")
    if not isinstance(robot_id, str):
        raise ConfigError(f"{where}.robot_id: expected a string, got {robot_id!r}")
    table = f"{where} [{imu_table(doc, where)}]"
    cfg = imu_config_from(doc, where)
    overrides = {k: v for k, v in (("port", port), ("baud", baud)) if v is not None}
    try:
        cfg = dataclasses.replace(cfg, **overrides)   # validated again
    except ValueError as exc:
        key = str(exc).partition(":")[0]
        flags = {key: overrides[key]} if key in overrides else overrides   # the flag the check refused
        given = " ".join(f"--{k} {v}" for k, v in flags.items())
        raise ConfigError(f"{table} with {given}: {exc}") from None
    if not cfg.port:
        raise ConfigError(f"{table}.port: expected the IMU's serial port (or --port), got ''")
    bus = doc.get("bus", {})
    if isinstance(bus, dict) and "imu_driver" in bus:
        session = build(ZenohConfig, bus["imu_driver"], f"{where} [bus.imu_driver]")
    else:
        daemon = bus.get("daemon", {}) if isinstance(bus, dict) else {}
        listen = tuple(daemon.get("listen", ())) if isinstance(daemon, dict) else ()
        if not listen:
            raise ConfigError(f"{where}: expected [bus.imu_driver] or [bus.daemon].listen to reach the daemon")
        session = ZenohConfig(connect=listen)
    return robot_id, cfg, session


def run_imu_driver(cfg: ImuConfig, transport: Any, robot_id: str, *, duration_s: float | None = None,
                   stop: threading.Event | None = None) -> dict[str, Any]:
    """Publish every usable reading of the configured serial IMU until `duration_s` or `stop`.

    Returns the counters: `published`; `nonfinite` and `stale`, the readings dropped; `silent_s`, the
    time in gaps between published samples longer than `stale_timeout_s` (the start and the end
    included); the port's `stats`; and `failure`, why the run failed ('' if it did not: `run_failure`).
    """
    bus_key = topics.key(robot_id, "imu")
    source = f"mip:{cfg.port}"
    stop = stop or threading.Event()
    seq = nonfinite = stale = 0
    started = time.monotonic()
    last_published = started
    silent_s = 0.0

    def publish(reading) -> None:
        nonlocal seq, nonfinite, stale, last_published, silent_s
        t, quat, gyro, accel = reading
        now = time.monotonic()
        if not (np.all(np.isfinite(quat)) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            nonfinite += 1
            return
        if now - t > cfg.stale_timeout_s:
            stale += 1
            return
        transport.publish(bus_key, ImuSample(t=t, tick=seq, quat=quat, gyro=gyro, accel=accel, source=source,
                                             seq=seq))
        seq += 1
        if now - last_published > cfg.stale_timeout_s:
            silent_s += now - last_published
        last_published = now

    with SerialImu(cfg.port, cfg.baud, frames=MipFrames(cfg.base_from_sensor),
                   stale_timeout_s=cfg.stale_timeout_s) as imu:
        imu.listener = publish
        with contextlib.suppress(KeyboardInterrupt):
            stop.wait(duration_s)
        imu.listener = None
        stats = imu.stats()
    ended = time.monotonic()
    if ended - last_published > cfg.stale_timeout_s:
        silent_s += ended - last_published
    return {"key": bus_key, "published": seq, "nonfinite": nonfinite, "stale": stale, "silent_s": silent_s,
            "duration_s": ended - started, "stats": dataclasses.asdict(stats),
            "failure": run_failure(seq, nonfinite, stale, silent_s, ended - started, stats.last_error)}


def run_failure(published: int, nonfinite: int, stale: int, silent_s: float, duration_s: float,
                last_error: str) -> str:
    """Why a driver run failed, or '': it published nothing, or had no fresh sample for most of the run."""
    if published == 0:
        why = f"published no samples in {duration_s:.1f} s"
    elif silent_s > MAX_SILENT_FRACTION * duration_s:
        why = f"no fresh sample for {silent_s:.1f} s of the {duration_s:.1f} s run"
    else:
        return ""
    causes = [f"{n} {what} readings dropped" for n, what in ((nonfinite, "non-finite"), (stale, "stale")) if n]
    if last_error:
        causes.append(f"last error: {last_error}")
    if not causes:
        causes.append("nothing was refused: is the device streaming its IMU messages (docs/imu.md)?")
    return f"{why}; {'; '.join(causes)}"
