"""`locokit sim`: the MuJoCo bridge as its own real-time process on the bus.

Physics steps at its own rate on the wall clock (absolute deadlines); every step publishes
the sensor frame and the ground truth, and the newest joint command is applied as it comes.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bus import topics
from bus.errors import ConfigError, LocokitError
from bus.messages import AttackFrame, JointCommand, Perturbation
from deploy.clock import WallClock
from deploy.config import RunConfig
from deploy.stack import TRANSPORTS, make_mujoco_bridge, resolve

log = logging.getLogger("locokit.sim")
SIM_SPIN_S = 0.0002


@dataclass
class SimReport:
    steps: int
    sim_time_s: float
    wall_time_s: float
    commands: int
    rejected_commands: int
    missed_steps: int
    command_timeouts: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def run_sim(cfg: RunConfig, *, seed: int, duration_s: float | None, viewer: bool = False) -> SimReport:
    """Run until `duration_s` of wall time has passed (None: until interrupted)."""
    if viewer and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ConfigError("--viewer needs a display: neither DISPLAY nor WAYLAND_DISPLAY is set")
    bridge = make_mujoco_bridge(cfg, seed)
    transport = resolve(TRANSPORTS, "bus", cfg.bus.kind)(cfg.bus.sim)
    key = {name: topics.key(cfg.robot_id, name) for name in ("sensors", "truth", "joint_command", "perturbation",
                                                             "attack/applied")}
    # Every command, in order: with only the newest kept, a refused one that came after the daemon's pushed it out,
    # and the sim timed out while the daemon was commanding every tick.
    commands = transport.subscribe(key["joint_command"], JointCommand, "all")
    perturbations = transport.subscribe(key["perturbation"], Perturbation, "all")
    # The daemon says every tick which attack forces it applies (after its envelope); they expire like the
    # joint command does, so a daemon that dies does not leave them pushing.
    attacks = transport.subscribe(key["attack/applied"], AttackFrame, "latest")
    handle = None
    if viewer:
        import mujoco.viewer

        handle = mujoco.viewer.launch_passive(bridge.model, bridge.data)
    report = SimReport(0, 0.0, 0.0, 0, 0, 0, 0)
    bridge.open()
    bridge.activate()
    gc.collect()
    gc.freeze()  # as in the daemon: collections in the loop scan only the loop's own objects
    dt = bridge.model.opt.timestep
    wall0 = time.perf_counter()
    was_timed_out, k = False, 0
    attack_seen, attack_at, attack_on = 0, 0.0, False

    def publish_state() -> None:
        transport.publish(key["sensors"], bridge.read())
        transport.publish(key["truth"], bridge.ground_truth())

    try:
        # Hold the robot at its spawn pose, publishing, until a controller commands it.
        waiting = WallClock(spin_s=SIM_SPIN_S)
        while commands.received == 0 and (duration_s is None or waiting.now() < duration_s):
            publish_state()
            waiting.sleep_until(waiting.now() + dt)
        # A short spin: physics needs no sub-ms phase, and on 2 cores the daemon needs the CPU more.
        clock = WallClock(spin_s=SIM_SPIN_S)
        while commands.received and (duration_s is None or k * dt < duration_s):
            if clock.sleep_until(k * dt) > dt:  # far behind: skip ahead rather than burst
                skipped = int(clock.now() / dt) - k
                report.missed_steps += skipped
                k += skipped
            for command in commands.take():   # the last accepted one stands
                try:
                    bridge.write(command)
                    report.commands += 1
                except LocokitError as exc:
                    report.rejected_commands += 1
                    if report.rejected_commands <= 10 or report.rejected_commands % 1000 == 0:   # a flood: throttled
                        log.warning("rejected joint command #%d: %s", report.rejected_commands, exc)
            if attacks.received != attack_seen:
                attack_seen, attack_at = attacks.received, bridge.time
                a = attacks.latest()
                try:
                    bridge.set_attack_forces(a.base_force, a.foot_forces)
                    attack_on = bool(a.base_force.any() or a.foot_forces.any())
                except LocokitError as exc:
                    log.warning("rejected attack forces: %s", exc)
            elif attack_on and bridge.time - attack_at > cfg.robot.sim.command_timeout_s:
                bridge.set_attack_forces(np.zeros(3), np.zeros((len(cfg.robot.foot_names), 3)))
                attack_on = False
            for p in perturbations.take():
                try:
                    bridge.apply_wrench(p.body, p.force, p.torque)
                except LocokitError as exc:
                    log.warning("rejected perturbation: %s", exc)
            bridge.step()
            if bridge.timed_out and not was_timed_out:
                report.command_timeouts += 1
                log.warning("no joint command for %.0f ms: damping", cfg.robot.sim.command_timeout_s * 1e3)
            was_timed_out = bridge.timed_out
            publish_state()
            if handle is not None and k % 8 == 0:
                handle.sync()
            k += 1
    except KeyboardInterrupt:
        pass
    finally:
        report.steps, report.sim_time_s, report.wall_time_s = k, bridge.time, time.perf_counter() - wall0
        bridge.close()
        transport.close()
        if handle is not None:
            handle.close()
    return report
