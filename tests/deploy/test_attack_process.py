"""`locokit attack` on Zenoh: frames from the config's [bus.console] session reach a listener at the rate asked."""

from __future__ import annotations

import dataclasses
import socket
import time
from pathlib import Path

import numpy as np

from bus.messages import AttackFrame
from bus.topics import key
from bus.zenoh_transport import ZenohConfig, ZenohTransport
from deploy.attack_process import run_attack
from deploy.config import load_run_config

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_attack_process_publishes_on_zenoh_at_its_rate_and_ends_with_an_unarmed_frame():
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, console=ZenohConfig(connect=(endpoint,))))
    with ZenohTransport(ZenohConfig(listen=(endpoint,))) as daemon_side:
        inbox = daemon_side.subscribe(key(cfg.robot_id, "attack"), AttackFrame, "all")
        t0 = time.monotonic()
        report = run_attack(cfg, "st3", seed=1, rate_hz=50.0, duration_s=1.0)
        wall = time.monotonic() - t0
        frames = inbox.take()
        deadline = time.monotonic() + 2.0
        while (not frames or frames[-1].armed) and time.monotonic() < deadline:
            time.sleep(0.01)
            frames += inbox.take()
    assert report.frames == 50 and report.stopped == "duration"
    assert 0.95 < wall < 3.0
    # the first frames may go out before Zenoh has routed the subscription; the rest arrive, and the end marker
    armed = [f for f in frames if f.armed]
    assert len(armed) >= 40 and not frames[-1].armed
    forces = np.array([f.base_force for f in armed])
    np.testing.assert_allclose(np.hypot(forces[:, 0], forces[:, 1]), cfg.robot.attack.base_force_max_n)
