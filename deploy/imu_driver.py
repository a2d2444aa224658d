"""`locokit imu-driver`: a serial MIP IMU read by `SerialImu` and published as `ImuSample` on the bus.

The hardware bridge then reads it with `[imu] source = "bus"` (hw_bridge/imu_bus.py), so the
serial port can sit in another process or on another host than the daemon. docs/imu.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from pathlib import Path
from typing import Any

from bus import topics
from bus.errors import ConfigError
from bus.messages import ImuSample
from bus.records import build, load_toml
from hw_bridge.imu_config import ImuConfig, imu_config_from
from hw_bridge.imu_mip import MipFrames, SerialImu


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
    cfg = imu_config_from(doc, where)
    overrides = {k: v for k, v in (("port", port), ("baud", baud)) if v is not None}
    try:
        cfg = dataclasses.replace(cfg, **overrides)   # validated again
    except ValueError as exc:
        raise ConfigError(f"{where} [imu] with the command line's overrides: {exc}") from None
    if not cfg.port:
        raise ConfigError(f"{where} [imu].port: expected the IMU's serial port (or --port), got ''")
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
    """Publish every reading of the configured serial IMU until `duration_s` or `stop`; returns its counters."""
    bus_key = topics.key(robot_id, "imu")
    source = f"mip:{cfg.port}"
    stop = stop or threading.Event()
    seq = 0

    def publish(reading) -> None:
        nonlocal seq
        t, quat, gyro, accel = reading
        transport.publish(bus_key, ImuSample(t=t, tick=seq, quat=quat, gyro=gyro, accel=accel, source=source,
                                             seq=seq))
        seq += 1

    started = time.monotonic()
    with SerialImu(cfg.port, cfg.baud, frames=MipFrames(cfg.base_from_sensor),
                   stale_timeout_s=cfg.stale_timeout_s) as imu:
        imu.listener = publish
        with contextlib.suppress(KeyboardInterrupt):
            stop.wait(duration_s)
        imu.listener = None
        stats = imu.stats()
    return {"key": bus_key, "published": seq, "duration_s": time.monotonic() - started,
            "stats": dataclasses.asdict(stats)}
