"""scripts/train_from_scratch.sh's three stages are one chain.

Each stage must start from what the stage before it exports: a config naming another policy or pusher would make
a policy that no longer comes from the pipeline its card times. The training itself is
`bash scripts/train_from_scratch.sh <robot>` (25-35 minutes); here only its wiring.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from deploy.training.adversary_config import load_adversary_config
from deploy.training.config import load_train_config
from deploy.training.robustify import load_robustify_config

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "train_from_scratch.sh"
ROBOTS = ("a1", "anymal_c")


@pytest.mark.parametrize("robot", ROBOTS)
def test_each_stage_starts_from_the_stage_before(robot: str) -> None:
    base = load_train_config(ROOT / "configs" / "train" / f"{robot}_flat_700.toml")
    pusher = load_adversary_config(ROOT / "configs" / "attack" / f"{robot}_flat_700_base_force.toml")
    finetune = load_robustify_config(ROOT / "configs" / "robustify" / f"{robot}_flat_700_push.toml")

    assert pusher.policy_contract.path == base.export_dir / "policy.toml"
    assert finetune.policy_contract.path == base.export_dir / "policy.toml"
    assert finetune.adversary.path == pusher.export_dir / "adversary.toml"
    assert finetune.train.robot.name == base.robot.name == pusher.robot.name
    # the finetune runs the base's own networks and task (its init_std, learning rate and [task] table aside)
    for net in ("actor", "critic"):
        a, b = getattr(finetune.train, net), getattr(base, net)
        assert (a.hidden_dims, a.activation, a.obs_normalization) == (b.hidden_dims, b.activation, b.obs_normalization)
    assert finetune.train.task.kp == base.task.kp and finetune.train.task.rewards == base.task.rewards
    text = SCRIPT.read_text()
    for stage in ("train/${robot}_flat_700.toml", "attack/${robot}_flat_700_base_force.toml",
                  "robustify/${robot}_flat_700_push.toml"):
        assert stage in text, stage


def test_the_script_refuses_an_unknown_robot_before_it_sets_anything_up() -> None:
    r = subprocess.run(["bash", str(SCRIPT), "go2"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "usage: bash scripts/train_from_scratch.sh {a1|anymal_c}" in r.stderr
