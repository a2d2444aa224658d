"""Builds the combination a run uses from config: bridge, clock, transport, policy.

The only code that knows which combination it is in (ARCHITECTURE.md, "One daemon, three seams").
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping

import numpy as np

from bus.errors import ConfigError
from deploy.clock import CLOCKS
from deploy.config import SIM_BRIDGES, RunConfig
from deploy.daemon import Stack
from deploy.rt_publisher import InlinePublisher, ThreadedPublisher

BRIDGES = {"mujoco": "sim_bridge.bridge:MujocoBridge", "can": "hw_bridge.bridge:CanBridge"}
TRANSPORTS = {"inproc": "bus.inproc:InProcessTransport", "zenoh": "bus.zenoh_transport:ZenohTransport"}


def resolve(table: Mapping[str, str], seam: str, kind: str) -> type:
    if kind not in table:
        raise ConfigError(f"{seam}.kind: expected one of {sorted(table)}, got {kind!r}")
    module, _, attr = table[kind].partition(":")
    return getattr(importlib.import_module(module), attr)


def make_mujoco_bridge(cfg: RunConfig, seed: int, initial_joint_angles: Mapping[str, float] | None = None):
    """The sim bridge; it starts at the default pose, or at `initial_joint_angles` (a replay's logged pose)."""
    import dataclasses

    from sim_bridge.model import build_model

    if cfg.bridge.kind not in SIM_BRIDGES:   # a CAN config's bridge is built on its buses (make_can_bridge)
        raise ConfigError(f"{cfg.path} [bridge] kind = {cfg.bridge.kind!r}: the simulator needs a run config "
                          f"whose bridge is one of {list(SIM_BRIDGES)}, e.g. configs/a1_sim.toml; a CAN config's "
                          "simulated motors are `locokit emulate-can`'s")
    bridge_cls = resolve(BRIDGES, "bridge", cfg.bridge.kind)
    built = build_model(cfg.robot.model)
    if set(built.joint_names) != set(cfg.robot.joint_names):
        raise ConfigError(
            f"{cfg.robot_file} joint_names: expected the model's joints {list(built.joint_names)}, "
            f"got {list(cfg.robot.joint_names)}"
        )
    sim = cfg.robot.sim_config()
    if initial_joint_angles is not None:
        sim = dataclasses.replace(sim, initial_joint_angles=dict(initial_joint_angles))
    return bridge_cls(built, sim, np.random.default_rng(seed))


def make_can_bridge(cfg: RunConfig, transport):
    """The CAN bridge on the [can] section, and its IMU source (the caller closes both: the bridge first)."""
    from estimator.kinematics import urdf_joint_limits
    from hw_bridge.imu_config import make_imu_source
    from sim_bridge.model import urdf_path

    bridge_cls = resolve(BRIDGES, "bridge", cfg.bridge.kind)
    m = cfg.robot.model
    lower, upper, _ = urdf_joint_limits(urdf_path(m.urdf_package, m.urdf_file), cfg.robot.joint_names)
    imu = make_imu_source(cfg.can.imu, transport, cfg.robot_id)
    return bridge_cls(cfg.can, cfg.robot.joint_names, lower, upper, cfg.robot.damp.kd, imu,
                      period_s=cfg.daemon.control_period_s), imu


def make_estimator(cfg: RunConfig):
    """The ekf estimator on the robot's URDF (the one the simulator builds from), or None for "truth"."""
    if cfg.daemon.estimator == "truth":
        return None
    from estimator.kinematics import LegKinematics
    from estimator.leg_odometry import LegOdometryEstimator
    from sim_bridge.model import urdf_path

    m = cfg.robot.model
    try:
        kin = LegKinematics(urdf_path(m.urdf_package, m.urdf_file), cfg.robot.joint_names, cfg.robot.foot_names,
                            m.imu_link)
    except ValueError as exc:
        raise ConfigError(f"{cfg.robot_file}: leg kinematics: {exc}") from None
    return LegOdometryEstimator(cfg.robot.estimator, kin)


def make_watchdog(cfg: RunConfig):
    """The watchdog on the robot's URDF limits, or None with `watchdog = "off"` (sim only, checked at load)."""
    if cfg.daemon.watchdog == "off":
        return None
    from deploy.watchdog import JointLimits, Watchdog
    from estimator.kinematics import urdf_joint_limits
    from sim_bridge.model import urdf_path

    m = cfg.robot.model
    try:
        lower, upper, effort = urdf_joint_limits(urdf_path(m.urdf_package, m.urdf_file), cfg.robot.joint_names)
    except ValueError as exc:
        raise ConfigError(f"{cfg.robot_file}: joint limits: {exc}") from None
    return Watchdog(cfg.robot.watchdog, JointLimits(lower, upper, effort), cfg.robot.joint_names,
                    cfg.daemon.control_period_s)


def build_stack(cfg: RunConfig, *, lockstep: bool, seed: int,
                initial_joint_angles: Mapping[str, float] | None = None) -> Stack:
    """Open every part of the run's combination; the caller closes it with `Stack.close()`."""
    policy = None
    if cfg.policy_path is not None:
        import torch

        from deploy.policy import load_policy

        torch.set_num_threads(1)  # one core for the tick; determinism across runs

        policy = load_policy(cfg.policy_path, cfg.robot.joint_names, cfg.daemon.control_period_s)
    simulated = cfg.bridge.kind in SIM_BRIDGES
    if policy is not None and not simulated:   # refused before a motor is enabled, not clipped on the robot
        from hw_bridge.config import check_gains

        c = policy.contract
        check_gains(cfg.can, c.joint_names, {f"{cfg.policy_path} [gains]": (c.kp, c.kd)})
    if lockstep and not simulated:
        raise ConfigError(f"--lockstep: simulated time needs a simulator; the {cfg.bridge.kind} bridge drives a robot "
                          "on the wall clock")
    inline = lockstep or cfg.bridge.process == "inline" or not simulated   # a hardware bridge is in this process
    transport_cls = resolve(TRANSPORTS, "bus", "inproc" if lockstep else cfg.bus.kind)
    transport = transport_cls() if lockstep else transport_cls(cfg.bus.daemon)
    estimator = make_estimator(cfg)
    stack = Stack(bridge=None, clock=None, transport=transport, truth=None, policy=policy, estimator=estimator,
                  publish_inputs=inline, lockstep=lockstep, closers=[transport.close], watchdog=make_watchdog(cfg),
                  seed=seed)
    try:
        # Lockstep publishes in line, so a run's log is in tick order and reproducible.
        stack.monitor = (InlinePublisher if lockstep else ThreadedPublisher)(transport)
        stack.closers.append(stack.monitor.close)
        if not simulated:
            bridge, imu = make_can_bridge(cfg, transport)
            stack.closers.append(imu.close)
        elif inline:
            bridge = make_mujoco_bridge(cfg, seed, initial_joint_angles)
        else:
            from deploy.bus_bridge import BusBridge

            # The command goes out through the publisher thread too, first in the tick's batch: the tick
            # itself never waits on Zenoh (a put took up to 1.6 ms at p99 on the tick thread).
            bridge = BusBridge(transport, cfg.robot_id, publisher=stack.monitor)
        bridge.open()
        stack.closers.append(bridge.close)
        bridge.activate()
        stack.bridge = bridge
        stack.truth = bridge if simulated else None  # both sim bridges serve ground truth; a robot has none
        if estimator is None and getattr(bridge, "ground_truth", None) is None:
            raise ConfigError(f'[daemon] estimator = "truth" needs a simulator\'s ground truth, and the '
                              f'{cfg.bridge.kind} bridge has none: use estimator = "ekf"')
        # The clock starts last, so an inline bridge's physics starts with the first tick.
        stack.clock = resolve(CLOCKS, "clock", "sim" if lockstep else "wall")()
        if inline and simulated:
            stack.clock.on_advance(bridge.advance_to)
    except BaseException:
        stack.close()
        raise
    return stack
