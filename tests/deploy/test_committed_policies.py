"""The committed policies: small, both formats agree, and each walks its robot in the daemon.

The full bar (60 s at 0.4 m/s, the tracking grid, 2 x 200 push trials) is `locokit eval-policy`, and
its figures are in each card; here a 10 s walk keeps the suite fast.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.config import load_run_config
from deploy.export import default_golden_obs
from deploy.policy import load_policy
from deploy.policy_eval import command_trial
from deploy.training.export import network_digest

RUNS = {"a1": Path("configs/a1_sim.toml"), "anymal_c": Path("configs/anymal_c_sim.toml")}


FOLDERS = sorted(p for p in Path("configs/policies").iterdir() if p.is_dir())


CARDS = sorted(Path("configs").glob("*/*/CARD.md"))


@pytest.mark.parametrize("card", CARDS, ids=lambda p: p.parent.name)
def test_each_committed_card_names_the_weights_beside_it(card: Path) -> None:
    """A card's notes and evaluation describe the network whose digest it gives (and a re-export keeps them
    only for that network): a network replaced without its card fails here."""
    net = card.parent / ("adversary.pt" if card.parent.parent.name == "adversaries" else "policy.pt")
    assert f"| network weights | sha256 {network_digest(net)}" in card.read_text()


@pytest.mark.parametrize("robot", RUNS)
def test_the_run_configs_name_a_committed_policy(robot: str) -> None:
    cfg = load_run_config(RUNS[robot])
    assert cfg.policy_path is not None, f"{RUNS[robot]} should run its committed policy"
    assert cfg.policy_path.parent.resolve() in [f.resolve() for f in FOLDERS]


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_each_committed_policy_is_small_and_both_formats_agree(folder: Path) -> None:
    cfg = load_run_config(RUNS["anymal_c" if folder.name.startswith("anymal_c") else "a1"])
    for f in ("policy.pt", "policy.onnx", "policy.toml", "policy_onnx.toml", "CARD.md"):
        assert (folder / f).is_file(), f
        assert (folder / f).stat().st_size < 1_000_000, f
    ts = load_policy(folder / "policy.toml", cfg.robot.joint_names, 0.02)
    onnx = load_policy(folder / "policy_onnx.toml", cfg.robot.joint_names, 0.02)
    obs = np.stack([default_golden_obs(48) * s for s in (0.1, 1.0, 3.0)])
    for o in obs:
        np.testing.assert_allclose(ts.act(o), onnx.act(o), atol=1e-5)


@pytest.mark.parametrize("robot", RUNS)
def test_the_committed_policy_walks_forward_at_the_commanded_speed(robot: str) -> None:
    r = command_trial(load_run_config(RUNS[robot]), (0.4, 0.0, 0.0), duration_s=10.0, settle_s=2.0)
    assert not r.fell and r.tripped == ""
    vx, vy, wz = r.velocity.mean(axis=0)
    assert abs(vx - 0.4) < 0.05, (vx, vy, wz)
    assert abs(vy) < 0.1 and abs(wz) < 0.15
