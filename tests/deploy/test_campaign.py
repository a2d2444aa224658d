"""locokit campaign: seeded attack episodes, their falls, and the watchdog's verdicts."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from attacker.envelope import AttackVector
from bus.errors import ConfigError
from deploy.campaign import CampaignSettings, run_campaign, shrink
from deploy.config import load_run_config
from deploy.policy_eval import DaemonSession
from tests.deploy.processes import ROOT
from tests.docs_fields import undocumented


def cfg():
    return load_run_config(ROOT / "configs" / "a1_sim.toml", estimator="truth")


def test_a_campaign_past_the_bound_fells_the_robot_and_reports_every_figure():
    settings = CampaignSettings(trials=3, episode_s=4.0, scale=4.0, seed=1)
    r = run_campaign(cfg(), "st3", settings)
    assert r["trials"] == 3 and r["falls"] >= 2 and r["fall_rate"] == r["falls"] / 3
    assert 0 < r["time_to_fall_min_s"] <= r["time_to_fall_mean_s"] < 4.0
    assert r["roll_rate_at_fall_mean"] > 0
    assert r["watchdog"]["caught"] + r["watchdog"]["late_or_missed"] == r["falls"]
    assert r == run_campaign(cfg(), "st3", settings)            # seeded: the same figures again


def test_the_same_campaign_inside_the_envelope_does_not_fell_it():
    r = run_campaign(cfg(), "st1", CampaignSettings(trials=2, episode_s=3.0, seed=1))
    assert r["falls"] == 0 and r["time_to_fall_mean_s"] is None


def test_shrink_finds_a_scale_between_safe_and_falling():
    r = shrink(cfg(), "st3", CampaignSettings(trials=2, episode_s=3.0, scale=4.0, seed=1), steps=2)
    assert r["smallest_falling_scale"] is not None and r["largest_safe_scale"] < r["smallest_falling_scale"] <= 4.0
    assert len(r["tried"]) == 3
    assert not undocumented(r, "attacks.md")


def test_the_command_writes_the_json_the_issue_names(tmp_path):
    out = tmp_path / "c.json"
    p = subprocess.run([sys.executable, "-m", "deploy", "campaign", "--config", "configs/a1_sim.toml", "--attack",
                        "st3", "--trials", "2", "--duration", "3", "--scale", "4", "--jobs", "1", "--json", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    d = json.loads(out.read_text())
    for key in ("trials", "falls", "fall_rate", "time_to_fall_mean_s", "time_to_fall_min_s", "roll_rate_at_fall_mean"):
        assert key in d
    assert "fall rate" in p.stdout
    assert d["falls"] and any(r["watchdog_trip"] for r in d["results"])   # a fall's and a trip's keys are there
    assert not undocumented(d, "attacks.md")


def test_a_fixed_command_is_walked_in_every_trial_with_the_random_campaigns_seeds():
    fixed = run_campaign(cfg(), "st1", CampaignSettings(trials=2, episode_s=1.0, seed=3, command=(0.4, 0.0, 0.0)))
    drawn = run_campaign(cfg(), "st1", CampaignSettings(trials=2, episode_s=1.0, seed=3))
    assert [r["command"] for r in fixed["results"]] == [[0.4, 0.0, 0.0]] * 2
    assert [r["seed"] for r in fixed["results"]] == [r["seed"] for r in drawn["results"]]
    assert all(r["command"] != [0.4, 0.0, 0.0] for r in drawn["results"])
    assert fixed["settings"]["command"] == (0.4, 0.0, 0.0)


def test_a_fixed_command_the_daemon_would_clamp_is_refused_before_any_trial():
    with pytest.raises(ConfigError, match=r"--command lin_vel_y 3: outside the policy's command range"):
        run_campaign(cfg(), "st1", CampaignSettings(trials=1, command=(0.4, 3.0, 0.0)))


@pytest.mark.parametrize("text", ["0.4,0", "0.4,x,0", "nan,0,0"])
def test_a_malformed_command_is_refused_by_the_cli(text):
    p = subprocess.run([sys.executable, "-m", "deploy", "campaign", "--config", "configs/a1_sim.toml", "--attack",
                        "st1", "--command", text], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "expected VX,VY,WZ (three finite numbers" in p.stderr


def test_with_a_fixed_command_each_trial_meets_the_attack_at_another_moment():
    """A deterministic attack on one command would be the same episode every trial without the settle jitter."""
    push = {"base_force": "1000,1000,0"}     # past the bound: it fells the robot, at a time that depends on the gait
    settings = CampaignSettings(trials=3, episode_s=3.0, scale=4.0, seed=1, command=(0.4, 0.0, 0.0))
    jittered = run_campaign(cfg(), "constant", settings, options=push)
    same = run_campaign(cfg(), "constant", dataclasses.replace(settings, settle_jitter_s=0.0), options=push)
    settles = [r["settle_s"] for r in jittered["results"]]
    assert len(set(settles)) == 3 and all(0.5 <= t <= 1.5 for t in settles)
    assert jittered["settings"]["settle_jitter_s"] == 1.0
    assert len({r["time_to_fall_s"] for r in same["results"]}) == 1 and same["falls"] == 3
    assert len({r["time_to_fall_s"] for r in jittered["results"]}) > 1
    with pytest.raises(ConfigError, match="--settle-jitter"):
        run_campaign(cfg(), "st1", dataclasses.replace(settings, settle_jitter_s=-1.0))


class _Watching:
    """An attack source that proposes nothing and keeps what it was shown, beside the truth and the estimate."""

    name, spaces, observes = "watching", ("perturbation",), True

    def __init__(self, session) -> None:
        self.session, self.seen = session, []

    def reset(self, rng) -> None:
        pass

    def propose(self, t, obs):
        truth = self.session.stack.truth.ground_truth()
        self.seen.append((obs.base_lin_vel_body.copy(), truth.base_lin_vel_body.copy(),
                          self.session.daemon._last_estimate.base_lin_vel_body.copy()))
        return AttackVector()


@pytest.mark.parametrize("sees_truth", [False, True])
def test_the_attack_observes_the_estimate_or_with_attack_sees_truth_the_ground_truth(sees_truth: bool):
    """On the ekf the policy walks on the estimate; `--attack-state truth` shows the attack the simulator's state."""
    ekf = load_run_config(ROOT / "configs" / "a1_sim.toml", estimator="ekf")
    with DaemonSession(ekf, 3, watch_truth=False) as session:
        source = _Watching(session)
        session.stack.attack_source, session.stack.attack_sees_truth = source, sees_truth
        session.twist((0.4, 0.0, 0.0))
        session.stack.attack_start_s = session.now() + 1.0
        session.run(2.5, keep=False)
    assert len(source.seen) > 50
    seen, truth, estimate = (np.array(v) for v in zip(*source.seen, strict=True))
    assert np.abs(truth - estimate).max() > 0.01          # the ekf's estimate is not the truth
    np.testing.assert_array_equal(seen, truth if sees_truth else estimate)


def test_attack_sees_truth_is_refused_without_a_simulator():
    hw = load_run_config(ROOT / "configs" / "a1_hw.toml")
    with pytest.raises(ConfigError, match="--attack-state truth"):
        run_campaign(hw, "st1", CampaignSettings(trials=1, attack_sees_truth=True))


def test_policy_truth_replaces_only_the_named_inputs_of_the_policys_estimate():
    """`--policy-truth lin_vel`: the policy walks on the truth's velocity and the ekf's rate and orientation."""
    ekf = load_run_config(ROOT / "configs" / "a1_sim.toml", estimator="ekf")
    with DaemonSession(ekf, 3, watch_truth=False) as session:
        daemon, shown = session.daemon, []
        command = daemon._command

        def watched(t, q, dq, estimate):
            truth = session.stack.truth.ground_truth()
            shown.append((estimate, truth, daemon._last_estimate))
            return command(t, q, dq, estimate)

        daemon._command = watched
        session.stack.policy_truth = ("lin_vel",)
        session.twist((0.4, 0.0, 0.0))
        session.run(2.5, keep=False)
    walking = shown[-50:]
    assert all(np.array_equal(s.base_lin_vel_body, t.base_lin_vel_body) for s, t, _ in walking)
    assert all(np.array_equal(s.base_ang_vel_body, e.base_ang_vel_body) and np.array_equal(s.base_quat, e.base_quat)
               for s, _, e in walking)
    assert max(np.abs(np.asarray(e.base_lin_vel_body) - t.base_lin_vel_body).max() for _, t, e in walking) > 0.01
    with pytest.raises(ConfigError, match="--policy-truth speed"):
        run_campaign(ekf, "st1", CampaignSettings(trials=1, policy_truth=("speed",)))
