"""Every key of the evaluation commands' `--json` output, at every depth, is documented in the doc of its command.

Short runs of each, with the cases that add keys (a fall, a caught fall) provoked; the run summary, the campaign,
`compare`'s metrics.json, `log info --json` and the sim's and emulator's reports are checked where their own tests
make them."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from deploy.commands.eval_policy import SUITES
from deploy.config import load_run_config
from deploy.policy_eval import EvalSettings, evaluate
from deploy.watchdog_eval import WatchdogEvalSettings, evaluate_watchdog
from tests.docs_fields import undocumented

ROOT = Path(__file__).resolve().parents[2]


def _locokit_json(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / "out.json"
    p = subprocess.run([sys.executable, "-m", "deploy", *args, "--json", str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return json.loads(out.read_text())


def _pushed_hard(path: str):
    """The run config with its robot's push bound ×20, so that the push trials fell it and list their falls."""
    cfg = load_run_config(ROOT / path, estimator="truth", watchdog="off")
    robot = dataclasses.replace(cfg.robot, max_push_force_n=20 * cfg.robot.max_push_force_n)
    return dataclasses.replace(cfg, robot=robot)


def test_eval_policy_json_is_documented_in_docs_training_md():
    s = EvalSettings(walk_duration_s=1.0, settle_s=0.5, tracking_duration_s=0.2, push_trials=1, push_duration_s=2.0)
    r = evaluate(_pushed_hard("configs/a1_sim.toml"), SUITES, s, jobs=2)
    assert r["push"]["constant"]["fallen"], "the hard push should fell the robot, so that a fall's keys are there"
    assert not undocumented(r, "training.md")


def test_eval_watchdog_json_is_documented_in_docs_safety_md():
    s = WatchdogEvalSettings(walks=1, walk_s=1.0, push_trials=1, push_scales=(20.0,), push_s=3.0, settle_s=0.5)
    r = evaluate_watchdog(load_run_config(ROOT / "configs/a1_sim.toml"), s, jobs=2)
    assert any(t.get("fell") for t in r["trials"])
    assert not undocumented(r, "safety.md", dynamic=("groups", "caught_by_rule"))


def test_eval_estimator_json_is_documented_in_docs_estimator_md(tmp_path):
    r = _locokit_json(tmp_path, "eval-estimator", "--config", "configs/a1_sim.toml", "--duration", "2",
                      "--segment", "1")
    assert not undocumented(r, "estimator.md")


def test_screen_pushes_json_is_documented_in_docs_training_md(tmp_path):
    r = _locokit_json(tmp_path, "screen-pushes", "--config", "configs/train/a1_flat_700.toml", "--policy",
                      "configs/policies/a1_flat_700_push/policy.toml", "--trials", "4")
    assert not undocumented(r, "training.md")


def test_eval_adversary_json_is_documented_in_docs_adversaries_md(tmp_path):
    r = _locokit_json(tmp_path, "eval-adversary", "--config", "configs/attack/a1_flat_700_base_force.toml",
                      "--adversary", "configs/adversaries/a1_flat_700_base_force/adversary.toml", "--envs", "8")
    assert not undocumented(r, "adversaries.md")
