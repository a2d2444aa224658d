"""Adversary training: the config, the environment's envelope and observations, a tiny run that learns, the export
reloading and reproducing, and robustification's warm start and attacked share."""

from __future__ import annotations

import copy
import dataclasses
import json
import warnings
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import torch

from attacker.adversary import LearnedAdversary
from attacker.adversary_export import export_random_adversary
from attacker.observation import AttackObservation
from bus.errors import ConfigError
from deploy.training.adversary_config import load_adversary_config
from deploy.training.adversary_env import AdversaryEnv
from deploy.training.config import load_train_config
from deploy.training.export import NOTES_BEGIN, NOTES_END, network_digest

A1_ADVERSARY = Path("configs/attack/a1_base_force.toml")
ANYMAL_ADVERSARY = Path("configs/attack/anymal_c_base_force.toml")


def tiny_config(run_dir: Path, *, iterations: int = 12, **adversary):
    """64 A1s, 3 s episodes, one thread, the committed config's networks and PPO otherwise."""
    cfg = load_adversary_config(A1_ADVERSARY, num_envs=64, max_iterations=iterations, run_dir=run_dir,
                                export_dir=run_dir / "export")
    return dataclasses.replace(
        cfg, num_threads=1, runner=dataclasses.replace(cfg.runner, save_interval=100),
        task=dataclasses.replace(cfg.task, episode_length_s=3.0),
        adversary=dataclasses.replace(cfg.adversary, **adversary))


def test_the_committed_configs_load_and_take_the_policy_contracts_values():
    for path in (A1_ADVERSARY, ANYMAL_ADVERSARY):
        cfg = load_adversary_config(path)
        c = cfg.policy_contract
        assert cfg.task.kp == c.kp[0] and cfg.task.kd == c.kd[0] and cfg.task.action_scale == c.action_scale
        assert cfg.task.fall_tilt_deg == cfg.robot.fall_tilt_deg and cfg.task.max_push_force_n == 0
        dof = next(t for t in cfg.terms if t.name == "dof_pos")
        assert np.array_equal(dof.offset, c.default_joint_angles)   # "default_joint_angles" resolved


def test_bad_configs_are_refused_naming_the_key(tmp_path):
    text = A1_ADVERSARY.read_text().replace('"../', f'"{A1_ADVERSARY.parent.resolve()}/../')
    for old, new, key in [('outputs = ["base_force_x", "base_force_y"]', 'outputs = ["base_force_q"]', "base_force_q"),
                          ("[task]", "[task]\nkp = 30.0", "kp"),
                          ("rate_hz = 10.0", "rate_hz = 7.0", "rate_hz"),
                          ("envelope_scale = 1.0", 'envelope_scale = 1.0\noutput_range = { base_force_z = [0, 1] }',
                           "output_range"),
                          # a bool is no number (Python's True == 1), and the contract refuses keys it does not know
                          ("clip = 100.0", "clip = true", "clip"),
                          ("clip = 100.0", "clip = 100.0\nclamp = 1.0", "clamp"),
                          # drawn beyond the policy's [-1, 1], the commands would be clipped where it observes them
                          ("lin_vel_x = [-0.5, 0.5]", "lin_vel_x = [-1.5, 0.5]", r"lin_vel_x = \[-1.5, 0.5\]"),
                          # a traceback about orientation_max_deg, and numpy's about the seed, until 2026-12-25
                          ("envelope_scale = 1.0", "envelope_scale = 20.0",
                           r"envelope_scale = 20: the robot's \[attack\] envelope x 20 is past its limits"),
                          ("\nseed = 1\n", "\nseed = -1\n", "seed: expected an integer >= 0")]:
        bad = tmp_path / "bad.toml"
        assert old in text
        bad.write_text(text.replace(old, new, 1))
        with pytest.raises(ConfigError, match=key):
            load_adversary_config(bad)


def test_the_environment_holds_the_attack_inside_the_envelope(tmp_path):
    cfg = tiny_config(tmp_path, output_range={"base_force_y": (0.0, 1.0)}, rate_hz=50.0)   # one tick a step
    env = AdversaryEnv(cfg, num_envs=16)
    limit = cfg.robot.attack.base_force_max_n
    rng = np.random.default_rng(0)
    prev = env.applied.copy()
    for _ in range(60):
        _, _, dones, _ = env.step(torch.from_numpy(rng.uniform(-3, 3, (16, 2)).astype(np.float32)))
        f = env.applied[:, 6:9]
        assert np.all(np.abs(f[:, 0]) <= limit + 1e-9) and np.all(f[:, 1] >= 0) and np.all(f[:, 2] == 0)
        go_on = ~dones.numpy()
        assert np.all(np.abs(env.applied - prev)[go_on] <= 0.1 * limit + 1e-9)   # 10 % of the range per tick
        assert np.array_equal(env.env.attack_base_force, f)
        prev = env.applied.copy()


def test_the_adversary_sees_in_training_what_it_sees_at_run_time(tmp_path):
    """The same state, observed by the training environment and by the run-time source from bus messages."""
    cfg = tiny_config(tmp_path)
    env = AdversaryEnv(cfg, num_envs=4)
    for _ in range(7):
        env.step(torch.full((4, 2), 0.5))
    contract = export_random_adversary(tmp_path / "adv", rng=np.random.default_rng(1),
                                       terms=cfg.observation_table["terms"], outputs=cfg.adversary.outputs,
                                       rate_hz=50.0, joint_names=cfg.policy_contract.joint_names)
    source = LearnedAdversary(cfg.robot.attack, period_s=0.02, contract=contract)
    source._last_output = env.attack.last_output[2].copy()
    e = env.env
    lin, ang = e.base_velocities()
    names = tuple(reversed(cfg.policy_contract.joint_names))   # a bridge's own order: mapped by name
    order = [cfg.policy_contract.joint_names.index(n) for n in names]
    seen = AttackObservation(base_lin_vel_body=lin[2], base_ang_vel_body=ang[2], base_quat=e.qpos[2, 3:7],
                             command=e.commands[2], joint_names=names, joint_pos=e.qpos[2, e._qadr][order],
                             joint_vel=e.qvel[2, e._dadr][order])
    np.testing.assert_allclose(source.observe(seen), env.get_observations()["adversary"][2].numpy(), atol=1e-6)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from deploy.training.adversary_trainer import train_adversary

    run_dir = tmp_path_factory.mktemp("adversary")
    torch.manual_seed(0)
    # the A1 pushed with up to 100 N (4 x its envelope): falls come early enough for 20 small iterations to learn
    cfg = tiny_config(run_dir, iterations=20, envelope_scale=4.0)
    result = train_adversary(cfg, progress=False, echo=lambda s: None)
    return cfg, result


def test_a_tiny_training_run_improves_the_adversarys_reward(tiny_run):
    _, result = tiny_run
    lines = [json.loads(line) for line in (result.run_dir / "progress.jsonl").open()]
    assert len(lines) == 20 and {"success_rate", "time_to_fall_s", "lipschitz_bound", "mean_abs_delta"} <= set(lines[0])
    rewards = np.array([ln["mean_step_reward"] for ln in lines])
    assert rewards[-4:].mean() > rewards[:4].mean() + 0.1, rewards   # measured: -1.05 to -0.57 (seed 0)
    assert lines[-1]["success_rate"] > 0.5


def test_the_exported_adversary_reloads_and_reproduces_the_checkpoint(tiny_run, tmp_path):
    from deploy.training.adversary_export import export_trained_adversary
    from deploy.training.adversary_trainer import load_adversary_actor

    cfg, result = tiny_run
    contract = export_trained_adversary(cfg, result.checkpoint, tmp_path, overrides="--max-iterations 20")
    assert (tmp_path / "adversary.pt").stat().st_size < 5e6
    # the card names the command that made it, with the options that changed what the config trains
    assert "--max-iterations 20` (seed" in (tmp_path / "CARD.md").read_text()
    assert f"| made with | mujoco {version('mujoco')}, torch {version('torch')}," in (tmp_path / "CARD.md").read_text()
    # notes a person added survive a re-export of the same weights (deploy/training/export.py)
    card = tmp_path / "CARD.md"
    card.write_text(card.read_text() + f"\n{NOTES_BEGIN}\nthe pusher of a pipeline\n{NOTES_END}\n")
    export_trained_adversary(cfg, result.checkpoint, tmp_path)
    assert f"sha256 {network_digest(tmp_path / 'adversary.pt')}" in card.read_text()
    assert "the pusher of a pipeline" in card.read_text() and "--max-iterations" not in card.read_text()
    source = LearnedAdversary(cfg.robot.attack, period_s=0.02, contract=contract)   # golden pair checked
    actor = load_adversary_actor(cfg, result.checkpoint)
    obs = np.random.default_rng(2).normal(size=(32, source.contract.obs_dim)).astype(np.float32)
    with torch.no_grad():
        expected = actor(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(source.network.forward_batch(obs), expected, atol=1e-6)


def _robustify_file(tmp_path: Path, extra: str) -> Path:
    """A robustify config for the A1 policy against a random adversary, with `extra` lines."""
    adversary = export_random_adversary(tmp_path / "adv", rng=np.random.default_rng(3))
    cfg_file = tmp_path / "robust.toml"
    root = Path("configs").resolve()
    cfg_file.write_text(f'''name = "robust"
train_config = "{root}/train/a1_flat.toml"
policy = "{root}/policies/a1_flat/policy.toml"
adversary = "{adversary}"
seed = 3
run_dir = "{tmp_path}/run"
export_dir = "{tmp_path}/export"
max_iterations = 1
''' + extra)
    return cfg_file


def test_robustify_finetunes_at_its_own_learning_rate_and_schedule(tmp_path):
    from deploy.training.robustify import load_robustify_config

    cfg = load_robustify_config(_robustify_file(tmp_path, 'learning_rate = 2.0e-5\nschedule = "fixed"\n'))
    assert cfg.train.algorithm.learning_rate == 2.0e-5 and cfg.train.algorithm.schedule == "fixed"
    _robustify_file(tmp_path, 'schedule = "cosine"\n')
    with pytest.raises(ConfigError, match="schedule"):
        load_robustify_config(tmp_path / "robust.toml")
    for bad in ("anchor_coef = -1.0\n", "anchor_coef = 0.1\nadversary_fraction = 1.0\n"):  # nothing to anchor on
        _robustify_file(tmp_path, bad)
        with pytest.raises(ConfigError, match="anchor_coef"):
            load_robustify_config(tmp_path / "robust.toml")
    # each value named with its range; "out of range: adversary_fraction=2.0, anchor_coef=0.1" until 2026-12-25,
    # and an envelope x 20 a ValueError about orientation_max_deg
    for bad, why in (("adversary_fraction = 2.0\n", r"adversary_fraction: expected 0 to 1, got 2\.0$"),
                     ("learning_rate = nan\n", "expected finite numbers"),
                     ("envelope_scale = 20.0\n", r"envelope_scale = 20: the robot's \[attack\] envelope x 20")):
        _robustify_file(tmp_path, bad)
        with pytest.raises(ConfigError, match=why):
            load_robustify_config(tmp_path / "robust.toml")


def test_robustify_can_push_harder_than_the_robots_bound(tmp_path):
    from deploy.training.robustify import RobustifyEnv, load_robustify_config

    plain = load_robustify_config(_robustify_file(tmp_path, ""))
    assert plain.train.task.max_push_force_n == plain.train.robot.max_push_force_n == 25.0
    cfg = load_robustify_config(_robustify_file(tmp_path, "push_force_scale = 1.5\nadversary_fraction = 0.0\n"),
                                num_envs=256)
    assert cfg.train.task.max_push_force_n == 37.5 and cfg.train.robot.max_push_force_n == 25.0
    env = RobustifyEnv(cfg)
    peak = 0.0
    for _ in range(150):   # 3 s: every environment starts a push within its first 1.5 s
        env.step(torch.zeros(256, 12))
        peak = max(peak, float(np.linalg.norm(env.env.xfrc[:, env.env.built.base_body_id, :2], axis=1).max()))
    assert 25.0 < peak <= 37.5
    _robustify_file(tmp_path, "push_force_scale = -1.0\n")
    with pytest.raises(ConfigError, match="push_force_scale"):
        load_robustify_config(tmp_path / "robust.toml")


def test_robustify_starts_from_the_exported_policy_and_attacks_only_its_share(tmp_path):
    from deploy.training.robustify import RobustifyEnv, load_robustify_config, warm_start_from_export
    from deploy.training.trainer import make_runner

    cfg = load_robustify_config(_robustify_file(tmp_path, "adversary_fraction = 0.25\n"), num_envs=16)
    env = RobustifyEnv(cfg)
    runner, _ = make_runner(cfg.train, env)
    warm_start_from_export(cfg)(runner)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        exported = torch.jit.load(str(Path("configs/policies/a1_flat/policy.pt")))
    obs = torch.from_numpy(np.random.default_rng(4).normal(size=(8, 48)).astype(np.float32))
    with torch.no_grad():
        torch.testing.assert_close(runner.alg.get_policy().as_jit()(obs), exported(obs))
    assert torch.allclose(runner.alg.actor.distribution.std_param, torch.tensor(cfg.file.init_std))
    for _ in range(30):
        env.step(torch.zeros(16, 12))
    pushed = np.any(env.env.attack_base_force != 0, axis=1)
    assert pushed[:4].any() and not pushed[4:].any()


def _anchored_update(tmp_path: Path, coef: float) -> tuple[float, float, dict]:
    """One PPO update at a high, fixed learning rate from the A1 policy; returns the anchor loss against the start
    policy on the rollout's unattacked observations before and after it, and the update's losses."""
    from deploy.training.anchor import anchor_loss, install_anchor
    from deploy.training.robustify import RobustifyEnv, load_robustify_config, warm_start_from_export
    from deploy.training.trainer import make_runner

    torch.manual_seed(0)
    extra = f'adversary_fraction = 0.25\nanchor_coef = {coef}\nlearning_rate = 1.0e-2\nschedule = "fixed"\n'
    cfg = load_robustify_config(_robustify_file(tmp_path, extra), num_envs=16)
    assert cfg.file.anchor_coef == coef
    env = RobustifyEnv(cfg)
    runner, _ = make_runner(cfg.train, env)
    warm_start_from_export(cfg)(runner)
    alg = runner.alg
    start = copy.deepcopy(alg.actor)
    if coef > 0:
        install_anchor(alg, torch.from_numpy(~env.attack.attacked), coef)
    alg.train_mode()
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(cfg.train.runner.num_steps_per_env):
            actions = alg.act(obs)
            obs, rewards, dones, extras = env.step(actions)
            alg.process_env_step(obs, rewards, dones, extras)
        alg.compute_returns(obs)
    unattacked = alg.storage.observations[:, 4:].flatten(0, 1).clone()
    with torch.no_grad():
        before = float(anchor_loss(alg.actor, start, unattacked))
    losses = alg.update()
    with torch.no_grad():
        return before, float(anchor_loss(alg.actor, start, unattacked)), losses


def test_the_anchor_holds_the_unattacked_actions_near_the_start_policy(tmp_path):
    before, free, _ = _anchored_update(tmp_path / "free", 0.0)
    assert before == 0.0 and free > 0.0
    before, anchored, losses = _anchored_update(tmp_path / "anchored", 10.0)
    assert before == 0.0
    assert anchored < 0.5 * free, (anchored, free)
    assert losses["anchor"] > 0.0  # reported per update, as the trainer logs loss_<name>


def test_the_anchor_gradient_is_that_of_its_loss_on_unattacked_samples_and_skips_a_frozen_actor():
    from tensordict import TensorDict

    from deploy.training.anchor import anchor_loss, install_anchor

    class Actor(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.lin = torch.nn.Linear(5, 3)

        def forward(self, obs: TensorDict) -> torch.Tensor:
            return self.lin(obs["policy"])

    class Storage:
        observations = TensorDict({"policy": torch.randn(6, 3, 5)}, batch_size=[6, 3])  # (steps, envs)

    class Alg:  # what the anchor touches on rsl_rl's PPO
        num_mini_batches = 2
        actor = Actor()
        storage = Storage()

        def update(self) -> dict[str, float]:
            return {}

    alg = Alg()
    alg.optimizer = torch.optim.SGD(alg.actor.parameters(), lr=0.1)
    install_anchor(alg, torch.tensor([False, True, True]), 2.0)
    start = copy.deepcopy(alg.actor)
    with torch.no_grad():
        alg.actor.lin.weight.add_(0.1)
    torch.manual_seed(7)
    alg.optimizer.zero_grad()
    got = alg.actor.lin.weight.grad.clone()
    # the same draw by hand: 12 unattacked samples (envs 1 and 2), a mini-batch of 12 / 2
    torch.manual_seed(7)
    draw = Storage.observations[:, 1:].flatten(0, 1)[torch.randint(12, (6,))]
    alg.actor.zero_grad()
    (2.0 * anchor_loss(alg.actor, start, draw)).backward()
    torch.testing.assert_close(got, alg.actor.lin.weight.grad)
    assert got.abs().sum() > 0
    for p in alg.actor.parameters():  # the critic's warm-up freezes the actor: no anchor then
        p.requires_grad_(False)
    alg.optimizer.zero_grad()
    assert alg.actor.lin.weight.grad is None


def test_robustify_task_table_replaces_the_training_tasks_values(tmp_path):
    from deploy.training.robustify import load_robustify_config

    table = "[task]\nlin_vel_x = [-0.5, 0.5]\nzero_command_below = 0.0\n"
    cfg = load_robustify_config(_robustify_file(tmp_path, table))
    assert cfg.train.task.lin_vel_x == (-0.5, 0.5) and cfg.train.task.zero_command_below == 0.0
    assert cfg.train.task.lin_vel_y == (-1.0, 1.0) and cfg.task_overrides == {"lin_vel_x": [-0.5, 0.5],
                                                                              "zero_command_below": 0.0}
    cfg = load_robustify_config(_robustify_file(tmp_path, "[task.rewards]\ntermination = -200.0\n"))
    assert cfg.train.task.rewards.termination == -200.0
    # a sub-table is merged key by key: ANYmal C's own scales (orientation -5, where the default is 0) stay
    anymal = Path("configs/train/anymal_c_flat.toml")
    base = load_train_config(anymal).task.rewards
    merged = load_train_config(anymal, task={"rewards": {"termination": -200.0}}).task.rewards
    assert merged == dataclasses.replace(base, termination=-200.0) and base.orientation == -5.0
    for bad, key in (("[task]\nmax_push_force_n = 50.0\n", "push_force_scale"),
                     ("[task]\nlin_vel_q = 1.0\n", "lin_vel_q"),
                     ("[task]\nzero_command_below = -1.0\n", "zero_command_below")):
        _robustify_file(tmp_path, bad)
        with pytest.raises(ConfigError, match=key) as err:
            load_robustify_config(tmp_path / "robust.toml")
        assert "robust.toml" in str(err.value)


def test_a_finetune_on_narrower_commands_keeps_the_start_policys_command_ranges(tmp_path):
    """The [task] table narrows what the finetune draws; the exported contract still names the commands the start
    policy is deployed for, so the daemon does not clamp an operator's 1 m/s to the finetune's 0.5."""
    from deploy.contract import load_contract
    from deploy.training.robustify import export_robust, load_robustify_config, robustify

    table = "critic_warmup_iterations = 0\n[task]\nlin_vel_x = [-0.5, 0.5]\nlin_vel_y = [-0.25, 0.25]\n"
    cfg = load_robustify_config(_robustify_file(tmp_path, table), num_envs=16)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, num_threads=1))
    result = robustify(cfg, progress=False)
    written = export_robust(cfg, result.checkpoint)
    a1 = load_contract(Path("configs/policies/a1_flat/policy.toml"), cfg.train.robot.joint_names, 0.02)
    out = load_contract(written["torchscript"], cfg.train.robot.joint_names, 0.02)
    assert cfg.train.task.lin_vel_x == (-0.5, 0.5)
    assert out.command_ranges == a1.command_ranges and out.command_ranges["lin_vel_x"] == (-1.0, 1.0)
    assert "keeps the start policy's command ranges" in (cfg.train.export_dir / "CARD.md").read_text()
