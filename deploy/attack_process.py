"""`locokit attack`: a source's proposals on the Zenoh bus, as a process of its own.

The session is the run config's `[bus.console]` (it reaches the daemon). A source that observes
(`learned`) reads `state` and `status` from the daemon and `sensors` from `locokit sim`, which
listens, so gossip introduces the two.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from attacker.attack_loop import AttackRunReport, run_attack_loop
from attacker.sources import adversary_spec, make_source
from bus.errors import ConfigError
from deploy.clock import WallClock
from deploy.config import RunConfig

MAX_RATE_HZ = 1000.0


def run_attack(cfg: RunConfig, source: str, *, seed: int = 0, rate_hz: float | None = None,
               duration_s: float | None = None, scale: float = 1.0, options: Mapping[str, Any] | None = None,
               stop: threading.Event | None = None) -> AttackRunReport:
    """Publish `source` on locokit/<robot_id>/attack at `rate_hz` (default: the daemon's tick rate)."""
    from bus.zenoh_transport import ZenohTransport

    rate_hz = rate_hz if rate_hz is not None else 1.0 / cfg.daemon.control_period_s
    # The daemon reads the latest frame once a tick; a loop asked for far more misses every deadline and sends
    # nothing, and a scale whose proposals overflow goes on the wire as null, which the daemon applies as 0.
    if rate_hz > MAX_RATE_HZ:
        raise ConfigError(f"--rate-hz {rate_hz:g}: expected at most {MAX_RATE_HZ:g} frames/s (the daemon takes one "
                          f"a tick, {1.0 / cfg.daemon.control_period_s:g} Hz)")
    widest = cfg.robot.attack.limits(len(cfg.robot.foot_names)).flat()
    if not np.all(np.isfinite(widest * scale)):
        raise ConfigError(f"--scale {scale:g}: the robot's [attack] ranges x scale are not finite numbers")
    if source == "learned" or adversary_spec(source) is not None:
        import torch

        torch.set_num_threads(1)   # one small network at a few Hz: a thread pool would only steal the daemon's core
    # sized by this process's copy of the robot's [attack] table; the daemon enforces its own
    src = make_source(source, cfg.robot.attack, period_s=1.0 / rate_hz, joint_names=cfg.robot.joint_names,
                      **dict(options or {}))
    transport = ZenohTransport(cfg.bus.console)
    try:
        return run_attack_loop(src, transport, WallClock(spin_s=0.0), robot_id=cfg.robot_id, rate_hz=rate_hz,
                               rng=np.random.default_rng(seed), duration_s=duration_s, scale=scale, stop=stop)
    finally:
        transport.close()
