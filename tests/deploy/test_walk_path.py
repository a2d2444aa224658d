"""A legged_gym-layout policy runs unchanged through the daemon's walk path, TorchScript and ONNX."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from bus.codec import decode
from bus.errors import ConfigError
from bus.messages import JointCommand
from deploy.config import load_run_config
from deploy.daemon import Daemon
from deploy.stack import build_stack
from deploy.zero_policy import export_zero_policy

A1 = Path(__file__).resolve().parents[2] / "configs" / "a1_sim.toml"


@pytest.fixture(scope="module")
def contracts(tmp_path_factory):
    cfg = load_run_config(A1)
    return export_zero_policy(cfg.robot, tmp_path_factory.mktemp("zero_policy"))


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_legged_gym_policy_walks_the_walk_path_and_targets_the_default_pose(contracts, fmt):
    cfg = load_run_config(A1, policy=str(contracts[fmt]))
    stack = build_stack(cfg, lockstep=True, seed=0)
    commands: list[JointCommand] = []
    stack.transport.tap("locokit/a1/joint_command", lambda k, p: commands.append(decode(JointCommand, p)))
    try:
        daemon = Daemon(cfg, stack, target_mode="walk", twist=(0.4, 0.0, 0.0))
        s = daemon.run(4.0)
    finally:
        stack.close()
    kinds = [(e["kind"], e["rule"]) for e in s["events"]]
    assert kinds == [("mode", "stand"), ("mode", "walk")]
    assert daemon.mode == "walk"
    walk = commands[-1]
    default = np.array([cfg.robot.default_joint_angles[j] for j in walk.joint_names])
    # a zero action is the default pose with the contract's gains (legged_gym: kp 20, kd 0.5)
    np.testing.assert_allclose(walk.q_des, default, atol=1e-6)
    assert np.all(walk.kp == 20.0) and np.all(walk.kd == 0.5)
    assert not s["fell"]


def test_twist_is_clamped_to_the_policy_command_ranges(contracts):
    cfg = load_run_config(A1, policy=str(contracts["onnx"]))
    stack = build_stack(cfg, lockstep=True, seed=0)
    try:
        daemon = Daemon(cfg, stack, target_mode="walk", twist=(5.0, -3.0, 0.2))
        seen = []
        real_build = daemon.obs.build

        def spy(**kw):
            seen.append(kw["command_vxvywz"].copy())
            return real_build(**kw)

        daemon.obs.build = spy
        daemon.run(2.5)
    finally:
        stack.close()
    np.testing.assert_allclose(seen[-1], [1.0, -1.0, 0.2])


def test_walk_without_a_policy_is_refused_before_anything_moves():
    cfg = load_run_config(A1)
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, policy=""))
    stack = build_stack(cfg, lockstep=True, seed=0)
    try:
        with pytest.raises(ConfigError, match="walk needs a policy"):
            Daemon(cfg, stack, target_mode="walk")
    finally:
        stack.close()


def test_startup_walks_once_and_an_operator_stand_stays_standing(contracts):
    from bus import topics
    from bus.messages import ModeRequest

    cfg = load_run_config(A1, policy=str(contracts["onnx"]))
    stack = build_stack(cfg, lockstep=True, seed=0)
    try:
        daemon = Daemon(cfg, stack, target_mode="walk")
        daemon.run(3.0)
        assert daemon.mode == "walk"
        stack.transport.publish(topics.key("a1", "mode"), ModeRequest(t=0.0, tick=0, mode="stand", source="test"))
        daemon.run(4.0)  # longer than the stand ramp
    finally:
        stack.close()
    assert daemon.mode == "stand"
    assert [e.rule for e in daemon.stats.events if e.kind == "mode"] == ["stand", "walk", "stand"]
