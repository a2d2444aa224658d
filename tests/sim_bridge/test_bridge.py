"""The sim bridge protects itself: no joint command for its timeout and it damps on its own."""

from __future__ import annotations

import numpy as np

from bus.messages import JointCommand
from deploy.config import load_run_config
from deploy.stack import make_mujoco_bridge
from tests.deploy.processes import ROOT


def test_without_commands_for_its_timeout_the_bridge_damps_and_says_so():
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    robot = cfg.robot
    bridge = make_mujoco_bridge(cfg, seed=0)
    bridge.open()
    bridge.activate()
    n = len(bridge.joint_names)
    q0 = np.array([robot.default_joint_angles[j] for j in bridge.joint_names])
    stiff = JointCommand(t=0.0, tick=7, joint_names=bridge.joint_names, q_des=q0, dq_des=np.zeros(n),
                         kp=np.full(n, 60.0), kd=np.full(n, 2.0), tau_ff=np.zeros(n))
    assert bridge.read().bridge_fault == "" and bridge.read().command_tick == -1   # waiting is not a fault
    bridge.write(stiff)
    timeout, kd = robot.sim.command_timeout_s, robot.sim.timeout_damping_kd
    bridge.advance_to(timeout - 0.01)
    frame = bridge.read()
    assert frame.command_tick == 7 and frame.bridge_fault == "" and not bridge.timed_out
    bridge.advance_to(timeout + 0.01)
    assert bridge.timed_out and "damping on its own" in bridge.read().bridge_fault
    d, b = bridge.data, bridge.built
    dq = d.qvel[b.dof_adr].copy()
    bridge.step()                                    # the torque of this step comes from dq before it
    assert np.allclose(bridge.read().tau, np.clip(-kd * dq, -b.effort_limit_nm, b.effort_limit_nm))
    bridge.write(stiff)                              # a command again: following it, no fault
    assert bridge.read().bridge_fault == "" and not bridge.timed_out
    bridge.close()


def test_a_diverged_simulation_stops_and_says_so_instead_of_respawning_the_robot():
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    bridge = make_mujoco_bridge(cfg, seed=0)
    bridge.open()
    bridge.activate()
    bridge.advance_to(0.1)
    bridge.apply_wrench(cfg.robot.model.base_link, np.array([0.0, 0.0, 1e12]), np.zeros(3))  # blows up
    bridge.advance_to(0.5)
    assert bridge.diverged and "diverged" in bridge.read().bridge_fault
    t = bridge.time
    assert 0.1 <= t < 0.5                    # stopped where it diverged, not reset to 0
    bridge.advance_to(1.0)
    assert bridge.time == t                  # and it stays stopped
    bridge.close()


def test_a_finite_command_whose_pd_would_overflow_is_refused_and_the_last_one_stands():
    import dataclasses

    import pytest

    from bus.errors import BridgeError

    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    bridge = make_mujoco_bridge(cfg, seed=0)
    bridge.open()
    bridge.activate()
    n = len(bridge.joint_names)
    q0 = np.array([cfg.robot.default_joint_angles[j] for j in bridge.joint_names])
    stiff = JointCommand(t=0.0, tick=1, joint_names=bridge.joint_names, q_des=q0, dq_des=np.zeros(n),
                         kp=np.full(n, 60.0), kd=np.full(n, 2.0), tau_ff=np.zeros(n))
    bridge.write(stiff)
    huge = dataclasses.replace(stiff, tick=2, kp=np.full(n, 1e300), q_des=np.full(n, 1e300))
    # accepted until 2026-12-25 (found by fuzzing): the PD overflowed to NaN, MuJoCo zeroed it, the joints went limp
    with pytest.raises(BridgeError, match=r"joint command: q_des, kp beyond any joint's"):
        bridge.write(huge)
    bridge.advance_to(0.05)
    frame = bridge.read()
    assert frame.command_tick == 1 and np.all(np.isfinite(frame.tau)) and frame.bridge_fault == ""
    bridge.close()
