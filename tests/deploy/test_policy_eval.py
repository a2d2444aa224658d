"""The policy trials run in the daemon: what they measure, that they see falls, and the committed policies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.config import load_run_config
from deploy.policy_eval import command_trial, push_forces, push_trial, tracking_grid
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
