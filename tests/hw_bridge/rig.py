"""An in-process CAN rig: the emulator on python-can `virtual` buses (its own thread) and a CanBridge on them."""

from __future__ import annotations

import dataclasses
import itertools
import time
from pathlib import Path

import numpy as np

from deploy.config import load_run_config
from estimator.kinematics import urdf_joint_limits
from hw_bridge.bridge import CanBridge
from hw_bridge.emulator import CanEmulator
from hw_bridge.imu_source import ManualImu
from sim_bridge.model import urdf_path

ROOT = Path(__file__).resolve().parents[2]
_channels = itertools.count()
# Both ways the daemon polls: in the tick's read(), and ahead of the tick by a1_hw.toml's `poll_lead_s`.
POLL_LEADS = {"poll_at_tick": 0.0, "poll_ahead": load_run_config(ROOT / "configs" / "a1_hw.toml").can.poll_lead_s}


def virtual_config(imu_stale_s: float | None = None, **can_overrides):
    """configs/a1_hw.toml on fresh `virtual` buses; a generous reply timeout (two threads share the GIL here);
    `imu_stale_s` replaces [can.imu] stale_timeout_s."""
    cfg = load_run_config(ROOT / "configs" / "a1_hw.toml")
    k = next(_channels)
    buses = {name: dataclasses.replace(b, interface="virtual", channel=f"rig{k}_{name}")
             for name, b in cfg.can.buses.items()}
    if imu_stale_s is not None:
        can_overrides["imu"] = dataclasses.replace(cfg.can.imu, stale_timeout_s=imu_stale_s)
    can = dataclasses.replace(cfg.can, buses=buses, **({"reply_timeout_s": 0.01} | can_overrides))
    return dataclasses.replace(cfg, can=can)


def limits(cfg):
    m = cfg.robot.model
    lower, upper, _ = urdf_joint_limits(urdf_path(m.urdf_package, m.urdf_file), cfg.robot.joint_names)
    return lower, upper


def make_bridge(cfg, imu, **kw) -> CanBridge:
    lower, upper = limits(cfg)
    return CanBridge(cfg.can, cfg.robot.joint_names, lower, upper, cfg.robot.damp.kd, imu, **kw)


class Rig:
    def __init__(self, faults=(), imu_stale_s: float | None = None, **can_overrides) -> None:
        self.cfg = virtual_config(imu_stale_s, **can_overrides)
        self.imu = ManualImu()
        self.emulator = CanEmulator(self.cfg, faults=faults, imu_sink=self.imu.put).start()
        self.bridge = make_bridge(self.cfg, self.imu, imu_wait_s=1.0)

    def default_q(self) -> np.ndarray:
        return np.array([self.cfg.robot.default_joint_angles[j] for j in self.cfg.robot.joint_names])

    def close(self) -> None:
        try:
            self.bridge.close()
        finally:
            self.emulator.stop()


def eventually(condition, timeout_s: float = 2.0) -> bool:
    """The emulator thread acts on a frame a moment after it is sent."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True
