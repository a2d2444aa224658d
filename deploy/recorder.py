"""`locokit record`: every message on a robot's bus to MCAP, from a process of its own.

A Zenoh session on the run config's `[bus.recorder]` endpoints taps `locokit/<robot_id>/**`;
log times are this process's monotonic clock from its start (one clock for every sender, whose
own `t` may be sim time or another host's clock). The file is an `McapFile` like the daemon's
log, with the same Foxglove channels and the same flushes.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from bus import topics
from bus.errors import ConfigError
from deploy.config import RunConfig
from deploy.mcap_log import McapFile, check_log_path
from deploy.runner import log_metadata


def record_bus(cfg: RunConfig, out: Path | str, *, duration_s: float | None = None,
               stop: threading.Event | None = None) -> dict[str, Any]:
    """Record until `duration_s` has passed, `stop` is set, or Ctrl-C; returns counts."""
    from bus.zenoh_transport import ZenohTransport

    stop = stop or threading.Event()
    check_log_path(out, "--out")   # `--out` its own config overwrote the config in silence, until 2026-12-25
    meta = log_metadata(cfg, seed=-1, lockstep=False, mode="", twist=(0.0, 0.0, 0.0), recorder=True)
    file = McapFile(out, robot_id=cfg.robot_id, metadata=meta, base_frame=cfg.robot.model.base_link)
    lock = threading.Lock()
    t0 = time.monotonic()
    failed: list[str] = []   # why the file could not be written on (a full disk): the recording ends there

    def cannot_write(exc: OSError) -> str:
        return f"{out}: cannot write ({exc.strerror or exc}) after {file.messages} messages"

    def on_payload(key: str, payload: bytes) -> None:
        stamp = int((time.monotonic() - t0) * 1e9)
        with lock:
            if not stop.is_set():
                try:
                    file.add(key, stamp, payload)
                except OSError as exc:
                    failed.append(cannot_write(exc))
                    stop.set()

    transport = ZenohTransport(cfg.bus.recorder)
    try:
        transport.tap(f"{topics.PREFIX}/{cfg.robot_id}", on_payload)
        try:
            while not stop.wait(0.1):
                if duration_s is not None and time.monotonic() - t0 >= duration_s:
                    break
                with lock:  # a quiet bus still gets its data to disk within the flush interval
                    try:
                        file.flush_if_due()
                    except OSError as exc:
                        failed.append(cannot_write(exc))
                        break
        except KeyboardInterrupt:  # Ctrl-C / SIGTERM: a clean end of the file
            pass
    finally:
        stop.set()
        transport.close()
        with lock:
            try:
                file.close()
            except OSError as exc:
                failed.append(f"{out}: cannot finish the file ({exc.strerror or exc})")
    if failed:
        raise ConfigError(f"{failed[0]}; `locokit log recover {out}` saves what reached the disk")
    return {"log": str(out), "duration_s": time.monotonic() - t0, "messages": file.messages,
            "topics": dict(sorted(file.counts().items()))}
