"""locokit replay: the logged run again in simulation, its inputs put back at the ticks they reached."""

from __future__ import annotations

import numpy as np
import pytest

from bus import topics
from bus.errors import ConfigError
from bus.messages import Perturbation, TwistCommand
from deploy.compare import compare_runs
from deploy.config import load_run_config
from deploy.daemon import Daemon
from deploy.mcap_log import McapRecorder
from deploy.replay import read_logged_run, replay
from deploy.runner import log_metadata
from deploy.stack import build_stack
from tests.deploy.processes import ROOT


def logged_session(path, seed: int = 3):
    """A lockstep walk with a twist change and a push sent on the bus mid-run, logged."""
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml")
    stack = build_stack(cfg, lockstep=True, seed=seed)
    try:
        daemon = Daemon(cfg, stack, target_mode="walk", twist=(0.3, 0.0, 0.0))
        stack.record_ticks = True
        recorder = McapRecorder(path, transport=stack.transport, robot_id=cfg.robot_id, now=stack.clock.now,
                                metadata=log_metadata(cfg, seed=seed, lockstep=True, mode="walk", twist=(0.3, 0, 0)),
                                base_frame=cfg.robot.model.base_link)
        key = {n: topics.key(cfg.robot_id, n) for n in ("twist", "perturbation")}
        daemon.run(3.0)
        stack.transport.publish(key["twist"], TwistCommand(t=stack.clock.now(), tick=0, vx=0.5, vy=0.1, wz=0.3))
        daemon.run(0.5)
        push = np.array([0.0, 15.0, 0.0])
        stack.transport.publish(key["perturbation"], Perturbation(t=stack.clock.now(), tick=0, body="trunk",
                                                                   force=push, torque=np.zeros(3)))
        daemon.run(1.0)
        stack.transport.publish(key["perturbation"], Perturbation(t=stack.clock.now(), tick=0, body="trunk",
                                                                   force=np.zeros(3), torque=np.zeros(3)))
        daemon.run(1.5)
        recorder.close()
    finally:
        stack.close()
    return path


def test_a_replay_of_a_lockstep_run_is_its_twin(tmp_path):
    log = logged_session(tmp_path / "run.mcap")
    logged = read_logged_run(log)
    assert [k.rsplit("/", 1)[1] for _, k, _ in logged.inputs] == ["twist", "perturbation", "perturbation"]
    summary = replay(log, tmp_path / "replay.mcap")
    assert summary["inputs"] == 3 and summary["start_pose"] == "logged" and not summary["fell"]
    m = compare_runs(log, tmp_path / "replay.mcap", tmp_path / "cmp", plots=False)
    assert m["alignment"]["shift_s"] == 0.0
    worst = max(j["rmse"] for j in m["joints"].values())
    assert worst < 1e-9, m["joints"]                     # same seed, same inputs at the same ticks
    assert m["overlap"]["samples"] >= 300


def test_replay_refuses_another_policy_and_its_own_output(tmp_path):
    log = logged_session(tmp_path / "run.mcap")
    with pytest.raises(ConfigError, match="must not overwrite"):
        replay(log, log)
    other = ROOT / "configs" / "policies" / "anymal_c_flat" / "policy.toml"
    import deploy.replay as r

    logged = read_logged_run(log)
    bad = r.LoggedRun({**logged.metadata, "policy_sha256": "0" * 64, "policy": str(other.parent.parent / "a1_flat" /
                                                                                  "policy.toml")},
                      logged.inputs, logged.first_q, logged.end_s)
    with pytest.raises(ConfigError, match="same policy"):
        r.replay_config(bad, log, None)
