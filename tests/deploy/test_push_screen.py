"""The batched push screen (deploy/training/push_screen.py) and robustify's [select], which exports the checkpoint
the screen ranks first."""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
import tomllib
from pathlib import Path

import pytest
import tomli_w
import torch

from bus.errors import ConfigError, ContractError
from deploy.commands import screen_pushes as cli
from deploy.training.config import load_train_config
from deploy.training.push_screen import PushScreen, load_screen_policy, screen_pushes, screen_task
from tests.deploy.test_adversary_training import _robustify_file

A1_TRAIN = Path("configs/train/a1_flat.toml")
A1_POLICY = Path("configs/policies/a1_flat_push/policy.toml")


def _a1(num_threads: int = 1):
    return dataclasses.replace(load_train_config(A1_TRAIN), num_threads=num_threads)


def _policy(path: Path = A1_POLICY):
    return load_screen_policy(_a1(), path)[0]


def test_the_screen_runs_the_daemons_trials_on_the_nominal_robot():
    cfg = _a1()
    t = screen_task(cfg.task, 8, cfg.robot.fall_tilt_deg)
    assert not (t.noise.enabled or t.randomize_friction or t.randomize_base_mass or t.push_robots)
    assert t.max_push_force_n == 0 and t.reset_base_vel == 0 and t.reset_joint_scale == (1.0, 1.0)
    assert t.fall_tilt_deg == cfg.robot.fall_tilt_deg and (t.kp, t.kd, t.action_scale) == (
        cfg.task.kp, cfg.task.kd, cfg.task.action_scale)


def test_the_pushes_reach_the_robot_and_the_falls_are_counted():
    """The committed push-robust A1 walks its trials at the bound; forces up to eight times it throw most."""
    cfg, policy = _a1(), _policy()
    at_bound = screen_pushes(cfg, policy, PushScreen(trials=16, duration_s=4.0))
    too_hard = screen_pushes(cfg, policy, PushScreen(trials=16, duration_s=4.0, force_scale=8.0))
    assert at_bound == {"constant": 0, "periodic": 0, "trials_per_kind": 8}
    assert too_hard["constant"] + too_hard["periodic"] >= 10, too_hard
    assert screen_pushes(cfg, policy, PushScreen(trials=16, duration_s=4.0, force_scale=8.0)) == too_hard


def test_bad_screens_and_policies_are_refused(tmp_path):
    with pytest.raises(ValueError, match="trials"):
        PushScreen(trials=7)
    stiffer = dataclasses.replace(_a1(), task=dataclasses.replace(_a1().task, kp=40.0))
    with pytest.raises(ContractError, match="kp"):   # the screen would run the policy at gains it was not trained for
        load_screen_policy(stiffer, A1_POLICY)
    with pytest.raises(ContractError, match="not joints of the robot"):
        load_screen_policy(_a1(), Path("configs/policies/anymal_c_flat/policy.toml"))
    with pytest.raises(SystemExit):
        cli.main(["--config", str(A1_TRAIN)])         # neither --policy nor --checkpoint
    # checked as the daemon checks a policy: a golden pair the network does not reproduce, and (the batch env runs
    # the robot's joint order) a contract listing the joints in another order, both screened in silence before
    export = tmp_path / "export"
    shutil.copytree(A1_POLICY.parent, export)
    doc = tomllib.loads((export / "policy.toml").read_text())
    golden = copy.deepcopy(doc)
    golden["golden"]["action"][0] += 1.0
    (export / "golden.toml").write_text(tomli_w.dumps(golden))
    with pytest.raises(ContractError, match=r"\[golden\]: act\(obs\) must reproduce"):
        load_screen_policy(_a1(), export / "golden.toml")
    swapped = copy.deepcopy(doc)
    names = swapped["policy"]["joint_names"]
    names[0:3], names[3:6] = names[3:6], names[0:3]   # the front legs' joints listed the other way round
    (export / "swapped.toml").write_text(tomli_w.dumps(swapped))
    with pytest.raises(ContractError, match="runs the robot's joint order"):
        load_screen_policy(_a1(), export / "swapped.toml")


def test_every_checkpoint_is_refused_or_loaded_before_the_first_is_screened(tmp_path, monkeypatch):
    from deploy.training import push_screen
    from deploy.training.trainer import train

    cfg = dataclasses.replace(load_train_config(A1_TRAIN, num_envs=4, max_iterations=1, run_dir=tmp_path / "run"),
                              num_threads=1)
    first = train(cfg, progress=False, echo=lambda s: None).checkpoint
    screened = []
    monkeypatch.setattr(push_screen, "screen_policy", lambda *a, **k: screened.append(a) or {})
    ranges = {k: getattr(cfg.task, k) for k in ("lin_vel_x", "lin_vel_y", "ang_vel_z")}
    # until 2026-12-25 the first was screened (minutes, at the default 1,024 trials) before the second was refused
    with pytest.raises(ConfigError, match=r"checkpoint: no such file .*model_9\.pt"):
        push_screen.screen_checkpoints(cfg, [first, tmp_path / "run" / "model_9.pt"], PushScreen(), ranges)
    with pytest.raises(ConfigError, match=r"checkpoint: .*run is a folder; expected a file"):
        push_screen.screen_checkpoints(cfg, [first, tmp_path / "run"], PushScreen(), ranges)
    assert screened == []
    push_screen.screen_checkpoints(cfg, [first], PushScreen(), ranges)
    assert len(screened) == 1


def _broken(checkpoint: Path, out: Path) -> Path:
    """The checkpoint with its actor's output bias pushed to +3: every joint target 0.75 rad off, a robot that falls."""
    c = torch.load(str(checkpoint), weights_only=False)
    c["actor_state_dict"]["mlp.4.bias"] += 3.0
    torch.save(c, out)
    return out


def test_select_exports_the_checkpoint_that_falls_least_not_the_last(tmp_path):
    from deploy.training.robustify import (
        SCREEN_FILE,
        export_robust,
        load_robustify_config,
        robustify,
        select_checkpoint,
    )

    table = "critic_warmup_iterations = 0\n[select]\ntrials = 8\nfrom_checkpoint = 0\n"
    cfg = load_robustify_config(_robustify_file(tmp_path, table), num_envs=16)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_threads=1))
    result = robustify(cfg, progress=False)                    # model_0.pt: one finetuning step off a1_flat
    last = _broken(result.checkpoint, tmp_path / "run" / "model_5.pt")
    _broken(result.checkpoint, tmp_path / "run" / "model_9.pt")  # past `last`: a stale file, not a candidate
    chosen, rows = select_checkpoint(cfg, last, log=lambda _: None)
    assert [r["checkpoint"] for r in rows] == ["model_0.pt", "model_5.pt"]
    assert chosen == result.checkpoint and rows[0]["falls"] < rows[1]["falls"] == 8, rows
    assert json.loads((tmp_path / "run" / SCREEN_FILE).read_text())["chosen"] == "model_0.pt"
    export_robust(cfg, chosen, rows)
    card = (tmp_path / "export" / "CARD.md").read_text()
    assert "Exported `model_0.pt`, the checkpoint that fell least in the batched push screen" in card
    assert "`model_5.pt` 8" in card and "then 1 of finetuning" in card

    # --select-only's default end is the run's own last checkpoint (its log's), not a later file left in the dir
    chosen, rows = select_checkpoint(cfg, log=lambda _: None)
    assert chosen == result.checkpoint and [r["checkpoint"] for r in rows] == ["model_0.pt"]

    plain = load_robustify_config(_robustify_file(tmp_path, "critic_warmup_iterations = 0\n"))
    with pytest.raises(ConfigError, match=r"needs a \[select\] table"):
        select_checkpoint(plain)


def test_the_screen_during_a_finetune_stops_it_at_a_clean_checkpoint_and_leaves_its_stream_alone(tmp_path):
    from deploy.training.robustify import CheckpointScreen, export_robust, load_robustify_config, robustify

    def run(table: str, name: str):
        cfg = load_robustify_config(_robustify_file(tmp_path / name, "critic_warmup_iterations = 0\n" + table),
                                    num_envs=16, max_iterations=3)
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_threads=1))
        screen = CheckpointScreen(cfg, log=lambda _: None) if cfg.file.select else None
        return robustify(cfg, progress=False, screen=screen), screen, cfg

    plain, _, _ = run("", "plain")
    watched, screen, _ = run("[select]\ntrials = 8\nfrom_checkpoint = 0\n", "watched")
    assert [r["checkpoint"] for r in screen.rows] == ["model_0.pt", "model_2.pt"]
    a, b = (torch.load(str(r.checkpoint), weights_only=False)["actor_state_dict"] for r in (plain, watched))
    assert all(torch.equal(a[k], b[k]) for k in a)            # screening moved no random draw of the finetune
    assert screen.rows[0]["falls"] == 0, screen.rows           # one PPO step off the push-trained a1_flat: none fall
    stopped, screen, cfg = run("[select]\ntrials = 8\nfrom_checkpoint = 0\nstop_when_none_fall = true\n", "stopped")
    assert stopped.iterations == 1 and stopped.checkpoint.name == "model_0.pt"
    assert len((tmp_path / "stopped" / "run" / "progress.jsonl").read_text().splitlines()) == 1
    export_robust(cfg, screen.choose(stopped.checkpoint), screen.rows)
    card = (tmp_path / "stopped" / "export" / "CARD.md").read_text()
    assert "then 1 (of up to 3) of finetuning" in card and "the finetune stopped there" in card


@pytest.mark.parametrize(("train", "policy"),
                         [("a1_flat", "a1_flat_push"), ("anymal_c_flat_700", "anymal_c_flat_700_push")])
def test_the_batched_tracking_grid_and_walk_give_the_daemons_figures(train, policy):
    """The same 45 commands as eval-policy's tracking suite, all at once, and its 60 s walk at 0.4 m/s: the RMSE
    and the speed its evaluation.json recorded."""
    from deploy.training.push_screen import screen_tracking, screen_walk

    cfg = dataclasses.replace(load_train_config(f"configs/train/{train}.toml"), num_threads=1)
    net, ranges = load_screen_policy(cfg, Path(f"configs/policies/{policy}/policy.toml"))
    evaluation = json.loads(Path(f"configs/policies/{policy}/evaluation.json").read_text())
    daemon, batched = evaluation["tracking"], screen_tracking(cfg, net, ranges)
    assert batched["commands"] == daemon["commands"] == 45 and batched["falls"] == daemon["falls"] == 0
    assert batched["rmse_lin"] == pytest.approx(daemon["rmse_lin"], abs=0.005)
    assert batched["rmse_yaw"] == pytest.approx(daemon["rmse_yaw"], abs=0.005)
    daemon, batched = evaluation["walk"], screen_walk(cfg, net)
    assert batched["command"] == daemon["command"] and batched["duration_s"] == daemon["duration_s"] == 60.0
    assert not batched["fell"] and not daemon["fell"]
    assert batched["mean_velocity"] == pytest.approx(daemon["mean_velocity"], abs=0.005)
    assert batched["speed_error"] == pytest.approx(daemon["speed_error"], abs=0.005)


def test_the_limits_rule_out_the_checkpoints_outside_them(tmp_path):
    from deploy.training.robustify import CheckpointScreen, load_robustify_config

    def row(name, falls, lin, yaw, speed, fell=False):
        return {"checkpoint": name, "falls": falls, "tracking": {"rmse_lin": lin, "rmse_yaw": yaw},
                "walk": {"mean_velocity": [speed, 0.0, 0.0], "speed_error": abs(speed - 0.4), "fell": fell}}

    rows = [row("model_0.pt", 0, 0.20, 0.10, 0.40), row("model_3.pt", 1, 0.12, 0.25, 0.40),
            row("model_5.pt", 3, 0.12, 0.10, 0.30), row("model_7.pt", 4, 0.12, 0.10, 0.40, fell=True),
            row("model_9.pt", 5, 0.13, 0.10, 0.39)]
    (tmp_path / "run").mkdir(parents=True)
    last = tmp_path / "run" / "model_9.pt"
    for limits, expected in (("", "model_0.pt"), ("max_tracking_rmse = 0.15", "model_3.pt"),
                             ("max_tracking_rmse = 0.15\nmax_yaw_rmse = 0.2", "model_5.pt"),
                             ("max_yaw_rmse = 0.2\nmax_walk_error = 0.05", "model_0.pt"),
                             ("max_tracking_rmse = 0.15\nmax_yaw_rmse = 0.2\nmax_walk_error = 0.05", "model_9.pt"),
                             ("max_tracking_rmse = 0.05", "model_0.pt")):   # none within: all are candidates
        cfg = load_robustify_config(_robustify_file(tmp_path, f"[select]\nfrom_checkpoint = 0\n{limits}\n"))
        screen = CheckpointScreen(cfg, log=lambda _: None)
        screen.rows = rows
        assert screen.choose(last).name == expected, limits
    for key in ("max_tracking_rmse", "max_yaw_rmse", "max_walk_error"):
        with pytest.raises(ConfigError, match=key):
            load_robustify_config(_robustify_file(tmp_path, f"[select]\nfrom_checkpoint = 0\n{key} = -1.0\n"))
