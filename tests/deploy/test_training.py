"""Training with rsl_rl on the batch environment: the config, a smoke run that learns, resume, export."""

from __future__ import annotations

import dataclasses
import json
import re
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import torch

from bus.errors import ConfigError
from deploy.policy import load_policy
from deploy.training.config import load_train_config
from deploy.training.export import (
    NOTES_BEGIN,
    NOTES_END,
    checkpoint_infos,
    export_checkpoint,
    network_digest,
    write_evaluation,
)
from deploy.training.trainer import load_actor, make_env, train
from deploy.training.versions import library_versions

A1_TRAIN = Path("configs/train/a1_flat.toml")
ANYMAL_TRAIN = Path("configs/train/anymal_c_flat.toml")


def smoke_config(run_dir: Path, *, iterations: int = 15, learning_rate: float = 1e-3, schedule: str = "adaptive"):
    """64 A1s, plain rewards (not clipped at 0, so penalties show learning early), no pushes, episodes from 0."""
    cfg = load_train_config(A1_TRAIN, num_envs=64, max_iterations=iterations, run_dir=run_dir,
                            export_dir=run_dir / "export")
    return dataclasses.replace(
        cfg, num_threads=1,
        runner=dataclasses.replace(cfg.runner, save_interval=5, init_at_random_ep_len=False),
        task=dataclasses.replace(cfg.task, only_positive_rewards=False, push_robots=False,
                                 push_force_duration_s=(0.0, 0.0)),
        algorithm=dataclasses.replace(cfg.algorithm, learning_rate=learning_rate, schedule=schedule))


def step_rewards(run_dir: Path) -> np.ndarray:
    return np.array([json.loads(line)["mean_step_reward"] for line in (run_dir / "progress.jsonl").open()])


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("smoke")
    train(smoke_config(run_dir), progress=False, echo=lambda s: None)
    return run_dir


def test_the_committed_configs_load_with_the_robots_push_bounds() -> None:
    a1, anymal = load_train_config(A1_TRAIN), load_train_config(ANYMAL_TRAIN)
    assert (a1.task.max_push_force_n, anymal.task.max_push_force_n) == (25.0, 100.0)
    assert (a1.task.kp, a1.task.kd, a1.task.action_scale) == (20.0, 0.5, 0.25)
    assert (anymal.task.kp, anymal.task.kd, anymal.task.action_scale) == (80.0, 2.0, 0.5)
    cfg = a1.rsl_rl_cfg()
    assert cfg["algorithm"]["class_name"] == "PPO" and cfg["actor"]["distribution_cfg"]["init_std"] == 1.0


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t.replace("desired_kl = 0.01\n", ""), "missing required field 'desired_kl'"),
    (lambda t: t.replace("num_envs = 1024", "num_envs = 1024\nmax_push_force_n = 50.0"), "robot file's max_push_"),
    (lambda t: t.replace("num_envs = 1024", "num_envs = 0"), "num_envs=0"),
    (lambda t: t.replace("clip_param = 0.2", "clip_param = 0.2\nclip = 1"), "unknown key(s) ['clip']"),
    (lambda t: t.replace('activation = "elu"', 'activation = "elo"', 1), "expected one of"),
    # loaded until 2026-12-25: a reversed range crashed the environment's build, the others trained on nonsense
    (lambda t: t.replace("lin_vel_x = [-1.0, 1.0]", "lin_vel_x = [1.0, -1.0]"), "lin_vel_x=(1.0, -1.0)"),
    (lambda t: t.replace("kp = 20.0", "kp = -20.0"), "kp=-20.0"),
    (lambda t: t.replace("friction_range = [0.5, 1.25]", "friction_range = [-1.0, 0.5]"), "friction_range="),
    (lambda t: t.replace("clip_obs = 100.0", "clip_obs = 0.0"), "clip_obs=0.0"),
    # trained on the defaults until 2026-12-25: the A1's gains for any robot
    (lambda t: t.replace("kp = 20.0\n", ""), "[task]: missing ['kp']"),
    (lambda t: t.replace("[task]", "[other]", 1), "[task]: missing ['kp', 'kd', 'action_scale']"),
    # numpy's traceback, OpenBLAS failing after the robots were built, and the export lost after the whole run,
    # until 2026-12-25
    (lambda t: re.sub(r"(?m)^seed = \d+", "seed = -1", t), "seed: expected an integer >= 0, got -1"),
    (lambda t: t.replace("num_threads = 2", "num_threads = 1000000"), "num_threads: expected 1 to 256"),
    (lambda t: re.sub(r'(?m)^export_dir = .*', 'export_dir = "../robots/a1.toml"', t),
     "a1.toml is a file; expected a folder (made if missing)"),
])
def test_a_bad_training_config_is_refused_naming_the_key(tmp_path: Path, edit, message: str) -> None:
    bad = tmp_path / "train" / "bad.toml"
    bad.parent.mkdir()
    (tmp_path / "robots").symlink_to(Path("configs/robots").resolve())
    bad.write_text(edit(A1_TRAIN.read_text()))
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_train_config(bad)


def test_an_added_mass_that_leaves_the_base_massless_is_refused_when_the_environment_is_built() -> None:
    cfg = load_train_config(A1_TRAIN, num_envs=4)
    cfg = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, added_mass_range=(-100.0, 1.0)))
    with pytest.raises(ConfigError, match=r"added_mass_range = \[-100.0, 1.0\]: expected a low end above -\d"):
        make_env(cfg)
    make_env(dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, randomize_base_mass=False)))  # not drawn


def test_a_short_run_learns_more_than_the_same_run_without_updates(trained: Path, tmp_path: Path) -> None:
    frozen = tmp_path / "frozen"
    train(smoke_config(frozen, learning_rate=1e-12, schedule="fixed"), progress=False, echo=lambda s: None)
    learned, still = step_rewards(trained), step_rewards(frozen)
    assert len(learned) == len(still) == 15
    # the first iterations hold the reset transient; after it the frozen policy's reward stays flat
    assert learned[-5:].mean() > still[-5:].mean() + 0.1 * abs(still[-5:].mean())
    assert learned[-5:].mean() > learned[2:5].mean()


def test_every_iteration_logs_reward_terms_episode_length_and_samples_per_second(trained: Path) -> None:
    lines = [json.loads(line) for line in (trained / "progress.jsonl").open()]
    assert [e["iteration"] for e in lines] == list(range(15))
    assert [e["samples"] for e in lines] == [64 * 24 * (i + 1) for i in range(15)]
    last = lines[-1]
    for key in ("samples_per_s", "mean_episode_length_s", "rew_tracking_lin_vel", "rew_torques", "loss_surrogate",
                "action_std", "learning_rate"):
        assert key in last, key
    assert all(e["samples_per_s"] > 0 for e in lines)
    assert sorted(p.name for p in trained.glob("model_*.pt")) == ["model_0.pt", "model_10.pt", "model_14.pt",
                                                                  "model_5.pt"]


def test_resume_continues_the_run_from_the_checkpoint(trained: Path, tmp_path: Path) -> None:
    run = tmp_path / "resumed"
    run.mkdir()
    (run / "progress.jsonl").write_text("".join(ln for ln in (trained / "progress.jsonl").open()
                                                if json.loads(ln)["iteration"] <= 12))
    cfg = smoke_config(run, iterations=13)
    before = load_actor(cfg, trained / "model_10.pt").state_dict()
    result = train(cfg, resume=trained / "model_10.pt", progress=False, echo=lambda s: None)
    lines = [json.loads(line) for line in (run / "progress.jsonl").open()]
    assert [e["iteration"] for e in lines] == list(range(13))  # 11, 12 rewritten by the resumed run
    assert lines[11]["samples"] == 64 * 24 * 12
    assert result.iterations == 13 and result.checkpoint == run / "model_12.pt"
    after = load_actor(cfg, result.checkpoint).state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # it trained on from there
    assert checkpoint_infos(result.checkpoint)["versions"] == library_versions()


def test_a_checkpoint_and_its_card_name_the_versions_that_trained_it_across_a_resume(trained: Path,
                                                                                      tmp_path: Path) -> None:
    old = torch.load(str(trained / "model_10.pt"), weights_only=False)
    old["infos"]["versions"] = library_versions() | {"mujoco": "4.0.1"}
    torch.save(old, tmp_path / "model_10.pt")
    cfg = dataclasses.replace(smoke_config(tmp_path / "run", iterations=12), export_dir=tmp_path / "export")
    result = train(cfg, resume=tmp_path / "model_10.pt", progress=False, echo=lambda s: None)
    made = checkpoint_infos(result.checkpoint)["versions"]
    assert made["mujoco"] == f"4.0.1, then {version('mujoco')}" and made["torch"] == version("torch")
    export_checkpoint(cfg, result.checkpoint)
    assert f"| made with | mujoco 4.0.1, then {version('mujoco')}, torch {version('torch')}," in (
        cfg.export_dir / "CARD.md").read_text()
    del old["infos"]["versions"]   # a checkpoint from before they were recorded
    torch.save(old, tmp_path / "model_10.pt")
    export_checkpoint(cfg, tmp_path / "model_10.pt")
    assert "| made with | not recorded in the checkpoint (locokit pinned mujoco 4.0.1," in (
        cfg.export_dir / "CARD.md").read_text()


def test_resume_past_the_end_is_refused(trained: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="leaves nothing to train"):
        train(smoke_config(tmp_path, iterations=10), resume=trained / "model_14.pt", progress=False)


def test_exported_files_reproduce_the_trained_network(trained: Path) -> None:
    cfg = smoke_config(trained)
    written = export_checkpoint(cfg, trained / "model_14.pt")
    actor = load_actor(cfg, trained / "model_14.pt")
    env = make_env(dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, num_envs=16)))
    obs = env.get_observations()["policy"]
    for _ in range(20):  # observations the policy meets, not only the golden one
        obs, *_ = env.step(actor(obs))
        obs = obs["policy"]
    with torch.inference_mode():
        expected = actor(obs).numpy()
    for fmt, contract in written.items():
        policy = load_policy(contract, cfg.robot.joint_names, 0.02)
        got = np.stack([policy.act(o.astype(np.float32)) for o in obs.numpy()])
        assert np.max(np.abs(got - expected)) < 1e-5, fmt
    card = (cfg.export_dir / "CARD.md").read_text()
    assert "seed 1" in card and "15 (checkpoint `model_14.pt`" in card and "tracking_lin_vel" in card
    assert f"| network weights | sha256 {network_digest(written['torchscript'].with_suffix('.pt'))}" in card
    assert f"| made with | mujoco {version('mujoco')}, torch {version('torch')}, " in card


def test_a_re_export_keeps_the_cards_notes_and_evaluation_only_for_the_same_weights(trained: Path,
                                                                                     tmp_path: Path) -> None:
    cfg = dataclasses.replace(smoke_config(trained), export_dir=tmp_path)
    export_checkpoint(cfg, trained / "model_14.pt")
    card = tmp_path / "CARD.md"
    notes = f"{NOTES_BEGIN}\nStage 1 of a pipeline; checked by hand.\n{NOTES_END}"
    card.write_text(card.read_text() + "\n" + notes + "\n")
    write_evaluation(card, "## Evaluation\n\nwalks 0.39 m/s")
    export_checkpoint(cfg, trained / "model_14.pt")   # the same network again
    again = card.read_text()
    assert again.count(NOTES_BEGIN) == 1 and "checked by hand" in again and again.count("walks 0.39 m/s") == 1
    export_checkpoint(cfg, trained / "model_10.pt")   # another network: its card says nothing of the old one
    other = card.read_text()
    assert "11 (checkpoint `model_10.pt`" in other and "checked by hand" not in other and "walks" not in other


def test_ctrl_c_keeps_a_checkpoint_of_the_last_finished_iteration(tmp_path: Path) -> None:
    said: list[str] = []

    def echo(text: str) -> None:  # the console line of iteration 10 comes before its checkpoint
        said.append(text)
        if len(said) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(smoke_config(tmp_path, iterations=15), progress=False, echo=echo)
    assert torch.load(tmp_path / "model_10.pt", weights_only=False)["infos"]["iteration"] == 10
    assert "--resume" in said[-1] and "model_10.pt" in said[-1]
    # A finetune (robustify's warm start) has no --resume to offer: it said to use one until 2026-12-25.
    said.clear()
    with pytest.raises(KeyboardInterrupt):
        train(smoke_config(tmp_path / "finetune", iterations=15), progress=False, echo=echo,
              warm_start=lambda runner: None)
    assert "model_10.pt" in said[-1] and "--resume" not in said[-1]


def _checkpoint_like(trained: Path, tmp_path: Path, edit) -> Path:
    d = torch.load(trained / "model_14.pt", weights_only=False, map_location="cpu")
    edit(d)
    path = tmp_path / "model_14.pt"
    torch.save(d, path)
    return path


def test_a_checkpoint_names_its_robot_and_is_refused_for_another_or_with_bad_weights(trained: Path,
                                                                                   tmp_path: Path) -> None:
    cfg = smoke_config(trained)
    assert checkpoint_infos(trained / "model_14.pt")["robot"] == "a1"
    other = _checkpoint_like(trained, tmp_path, lambda d: d["infos"].update(robot="anymal_c"))
    with pytest.raises(ConfigError, match="a checkpoint of the anymal_c robot, not of a1"):
        load_actor(cfg, other)   # the same network shapes: it used to export as the A1's policy in silence
    nan = _checkpoint_like(trained, tmp_path, lambda d: next(iter(d["actor_state_dict"].values())).fill_(np.nan))
    with pytest.raises(ConfigError, match="non-finite weights"):
        load_actor(cfg, nan)


@pytest.mark.parametrize("content", [b"", b"\x00garbage", None])
def test_a_file_that_is_not_a_checkpoint_is_refused_as_a_config_error(trained: Path, tmp_path: Path, content) -> None:
    path = tmp_path / "model_1.pt"
    if content is None:   # a TorchScript export in place of a checkpoint
        path.write_bytes((trained / "export" / "policy.pt").read_bytes() if (trained / "export" / "policy.pt").exists()
                         else b"PK\x03\x04")
    else:
        path.write_bytes(content)
    # a TorchScript export is named as one: torch.load warned and failed with an empty NotImplementedError, until
    # 2026-12-25
    export = content is None and path.read_bytes() != b"PK\x03\x04"
    why = "a TorchScript export .*, not a training checkpoint" if export else \
        "not a training checkpoint of this config's networks"
    with pytest.raises(ConfigError, match=why):
        load_actor(smoke_config(trained), path)
    with pytest.raises(ConfigError, match=why):
        train(smoke_config(tmp_path / "run", iterations=20), resume=path, progress=False)
