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


def test_a_replay_of_a_cut_log_says_it_replays_only_what_was_read(tmp_path, capsys):
    # it replayed the part before the cut as if it were the whole run, in silence, until 2026-12-25
    from deploy.commands.replay import main

    log = logged_session(tmp_path / "run.mcap")
    whole = replay(log, tmp_path / "whole.mcap")
    assert whole["log_damage"] == []
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: log.stat().st_size * 2 // 3])
    assert main([str(cut), "--out", str(tmp_path / "twin.mcap")]) == 0
    out = capsys.readouterr().out
    part = read_logged_run(cut)
    assert len(part.damage) == 1 and part.damage[0].startswith("read up to its cut at byte")
    assert part.end_s < whole["sim_time_s"] - 1.0   # the cut took over a second of the run
    assert f"  the log is damaged: {part.damage[0]}; replayed what was read" in out
