"""The committed adversaries: each loads through its contract (the golden pair checked), is small, and names the
policy it was trained against; the paper-setting ones fell their robot in the daemon at the paper's command."""

from __future__ import annotations

from pathlib import Path

import pytest

from attacker.adversary import LearnedAdversary
from attacker.adversary_contract import load_adversary_contract
from deploy.campaign import CampaignSettings, run_campaign
from deploy.config import load_run_config
from deploy.training.adversary_config import load_adversary_config
from tests.deploy.processes import ROOT

ADVERSARIES = sorted((ROOT / "configs" / "adversaries").glob("*/adversary.toml"))
RUN_CONFIG = {"a1": "a1_sim.toml", "anymal_c": "anymal_c_sim.toml"}


def test_there_are_committed_adversaries_for_both_robots():
    names = {p.parent.name for p in ADVERSARIES}
    assert {"a1_base_force", "anymal_c_base_force", "a1_base_force_forward", "anymal_c_base_force_forward",
            "a1_push_base_force_forward", "anymal_c_push_base_force_forward"} <= names


@pytest.mark.parametrize("path", ADVERSARIES, ids=lambda p: p.parent.name)
def test_a_committed_adversary_loads_reproduces_and_is_small(path: Path):
    robot = "anymal_c" if path.parent.name.startswith("anymal_c") else "a1"
    cfg = load_run_config(ROOT / "configs" / RUN_CONFIG[robot])
    LearnedAdversary(cfg.robot.attack, period_s=0.02, contract=path)   # refuses a network off its golden pair
    assert load_adversary_contract(path).file.stat().st_size < 5e6
    assert (path.parent / "CARD.md").read_text().startswith(f"# {path.parent.name}: a learned adversary")


# The paper-setting adversaries: against the trained policies, and against push-finetuned ones, which resist longer
# (1000 campaign trials, mean time to fall ANYmal C / A1: 1.83 / 1.55 s trained, 3.98 s on a1_flat_push, the A1's
# default until 2026-12-24; ANYmal C's default, anymal_c_flat_700_push, 4.78 s, against its adversary trained at three
# times the paper's budget).
FORWARD = {"a1_base_force_forward": 3.0, "anymal_c_base_force_forward": 3.0,
           "a1_push_base_force_forward": 5.0, "anymal_c_push_base_force_forward": 6.0}


@pytest.mark.parametrize("name", sorted(FORWARD))
def test_the_paper_setting_adversary_fells_its_robot_walking_forward(name: str):
    """At 0.4 m/s forward (what it was trained on) it fells the policy it was trained against inside the 10 s
    episode, every trial."""
    robot = "anymal_c" if name.startswith("anymal_c") else "a1"
    adversary = ROOT / "configs" / "adversaries" / name / "adversary.toml"
    attack = ROOT / "configs" / "attack" / f"{name}.toml"
    trained = load_adversary_config(attack)   # the loader train-adversary uses: its task and attacked policy
    t = trained.task
    assert t.lin_vel_x == (0.4, 0.4) and t.lin_vel_y == t.ang_vel_z == (0.0, 0.0)
    cfg = load_run_config(ROOT / "configs" / RUN_CONFIG[robot], policy=str(trained.policy_contract.path),
                          estimator="truth")
    r = run_campaign(cfg, str(adversary), CampaignSettings(trials=3, episode_s=8.0, seed=5, command=(0.4, 0.0, 0.0)))
    assert r["falls"] == 3 and r["time_to_fall_mean_s"] < FORWARD[name], r
