"""The policy trials run in the daemon: what they measure, that they see falls, and the committed policies."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from bus.errors import ConfigError
from deploy.config import load_run_config
from deploy.policy_eval import EvalSettings, command_trial, evaluate, push_forces, push_trial, tracking_grid
from deploy.zero_policy import export_zero_policy

A1_SIM = Path("configs/a1_sim.toml")


@pytest.fixture(scope="module")
def zero_cfg(tmp_path_factory: pytest.TempPathFactory):
    base = load_run_config(A1_SIM)
    contracts = export_zero_policy(base.robot, tmp_path_factory.mktemp("zero"), formats=("onnx",))
    return load_run_config(A1_SIM, policy=str(contracts["onnx"]))


def test_a_command_trial_samples_every_tick_after_the_settle_time(zero_cfg) -> None:
    r = command_trial(zero_cfg, (0.0, 0.0, 0.0), duration_s=1.0, settle_s=0.5)
    assert r.velocity.shape == (50, 3)
    assert not r.fell and r.tripped == ""
    assert np.max(np.abs(r.velocity)) < 0.1  # the zero policy holds its pose


def test_a_push_beyond_the_bound_topples_the_robot_and_the_trial_says_so(zero_cfg) -> None:
    sideways = np.array([[0.0, 400.0, 0.0]])  # 16x the A1's bound, held: it must go over
    r = push_trial(zero_cfg, (0.0, 0.0, 0.0), sideways, period_s=3.0, settle_s=0.2)
    assert r.fell and r.fall_time_s is not None
    gentle = push_trial(zero_cfg, (0.0, 0.0, 0.0), sideways / 100, period_s=1.0, settle_s=0.2)
    assert not gentle.fell


def test_push_forces_are_horizontal_within_the_bound_at_the_trials_rate() -> None:
    rng = np.random.default_rng(0)
    constant, hold = push_forces("constant", rng, 25.0, 10.0, 2.0)
    assert constant.shape == (1, 3) and hold == 10.0
    periodic, hold = push_forces("periodic", rng, 25.0, 10.0, 2.0)
    assert periodic.shape == (5, 3) and hold == 2.0  # 0.5 Hz over 10 s
    both = np.concatenate([constant, periodic])
    assert np.all(both[:, 2] == 0) and np.all(np.linalg.norm(both, axis=1) <= 25.0)


def test_the_tracking_grid_spans_the_policy_ranges_with_lateral_within_half_a_metre(zero_cfg) -> None:
    grid = np.array(tracking_grid(zero_cfg))
    assert grid.shape == (45, 3)
    assert (grid[:, 0].min(), grid[:, 0].max()) == (-1.0, 1.0)
    assert (grid[:, 1].min(), grid[:, 1].max()) == (-0.5, 0.5)
    assert (grid[:, 2].min(), grid[:, 2].max()) == (-1.0, 1.0)


def test_a_chosen_push_trial_runs_as_it_does_in_the_whole_suite(zero_cfg) -> None:
    # pushes to 8x the A1's bound against the zero policy: some trials topple it, some do not
    cfg = dataclasses.replace(zero_cfg, robot=dataclasses.replace(zero_cfg.robot, max_push_force_n=200.0))
    whole = EvalSettings(push_trials=6, push_duration_s=1.0, push_period_s=0.5, settle_s=0.2, seed=3)
    full = evaluate(cfg, ("push",), whole)["push"]
    fallen = {k: {f["trial"]: f for f in full[k]["fallen"]} for k in full}
    kept = {k: [i for i in range(6) if i not in fallen[k]] for k in full}
    assert fallen["constant"] and kept["constant"]
    chosen = (("constant", min(fallen["constant"])), ("constant", kept["constant"][0]))
    again = evaluate(cfg, ("push",), dataclasses.replace(whole, push_only=chosen))["push"]
    assert list(again) == ["constant"]  # no periodic trial was chosen, so none ran
    assert again["constant"]["trials"] == 2 and again["constant"]["only"] == sorted(i for _, i in chosen)
    assert again["constant"]["fallen"] == [fallen["constant"][chosen[0][1]]]  # same command, force and fall time


def test_a_push_trial_outside_the_suite_is_refused() -> None:
    with pytest.raises(ConfigError, match="constant:200"):
        EvalSettings(push_only=(("constant", 200),))
    with pytest.raises(ConfigError, match="sideways:1"):
        EvalSettings(push_only=(("sideways", 1),))
