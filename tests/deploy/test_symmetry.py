"""Left-right symmetry: the robot files' mirrors match MuJoCo's physics, rsl_rl trains with them, bad ones refused."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from bus.errors import ConfigError
from deploy.config import MirrorConfig, load_robot_config
from deploy.training.config import SymmetrySection, load_train_config
from deploy.training.symmetry import JointMirror, augment
from deploy.training.trainer import train
from sim_bridge.batch_env import BatchEnv, NoiseScales
from tests.deploy.test_training import smoke_config

ROBOTS = ("a1", "anymal_c")


def _mirror_state(env: BatchEnv, mirror: JointMirror) -> None:
    """Environment 1 := the mirror image of environment 0 across the world's xz plane (y -> -y)."""
    q, v = env.qpos[0].copy(), env.qvel[0].copy()
    q[1] *= -1.0                       # base y
    q[[4, 6]] *= -1.0                  # quaternion (w, x, y, z) -> (w, -x, y, -z)
    v[1] *= -1.0                       # linear velocity y
    v[[3, 5]] *= -1.0                  # angular velocity (a pseudo-vector): x and z change sign
    idx, sign = mirror.joint_index.numpy(), mirror.joint_sign.numpy()
    q[env._qadr] = env.qpos[0, env._qadr][idx] * sign
    v[env._dadr] = env.qvel[0, env._dadr][idx] * sign
    env.qpos[1], env.qvel[1] = q, v
    env.batch.forward(np.array([1]))


def mirror_drift(robot: str, mirror: JointMirror | None = None) -> float:
    """Largest gap (scaled observation units) between robot 1 and the mirror image of robot 0 over 0.6 s, both
    started from mirrored states, robot 1 under the mirrored actions; a spawn above the floor, so contacts too."""
    trained = load_train_config(Path(f"configs/train/{robot}_flat.toml"))  # the robot's own gains and scales
    cfg = trained.robot
    task = dataclasses.replace(trained.task, num_envs=2, noise=NoiseScales(enabled=False), push_robots=False,
                               max_push_force_n=0.0, randomize_friction=False, randomize_base_mass=False,
                               resampling_time_s=100.0)
    env = BatchEnv(cfg.model, cfg.joint_names, cfg.default_joint_angles, task, seed=0, nthread=1)
    mirror = mirror or JointMirror.of(cfg)
    env.reset()
    rng = np.random.default_rng(4)
    env.qpos[0, 3:7] = (q := np.array([1.0, 0.05, -0.03, 0.2])) / np.linalg.norm(q)
    env.qpos[0, env._qadr] += rng.uniform(-0.2, 0.2, 12)
    env.qvel[0, :6] = rng.uniform(-0.5, 0.5, 6)
    env.batch.forward(np.array([0]))
    _mirror_state(env, mirror)
    env.commands[0], env.commands[1] = (0.3, 0.2, -0.4), (0.3, -0.2, 0.4)

    def gap(obs: np.ndarray) -> float:
        return float(np.abs(mirror.observations(torch.from_numpy(obs[:1])).numpy()[0] - obs[1]).max())

    worst = gap(env.compute_observations())
    for _ in range(30):
        a = rng.uniform(-0.5, 0.5, 12)
        worst = max(worst, gap(env.step(np.stack([a, mirror.actions(torch.from_numpy(a)).numpy()]))[0]))
    return worst


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_mirrored_robot_answers_mirrored_actions_with_the_mirrored_observations(robot: str) -> None:
    """The robot file's [mirror] is the physics' own: MuJoCo keeps the two robots each other's mirror image
    (measured: A1 within 0.06, mostly its vertical speed, ANYmal C within 0.004). A mirror with the front
    thighs' signs flipped drifts by more than 0.5 from the first step."""
    assert mirror_drift(robot) < 0.1
    good = JointMirror.of(load_robot_config(Path(f"configs/robots/{robot}.toml")))
    sign = good.joint_sign.clone()
    sign[[1, 4]] *= -1.0
    broken = dataclasses.replace(good, joint_sign=sign, obs_sign=torch.cat([good.obs_sign[:12], sign, sign, sign]))
    assert mirror_drift(robot, broken) > 0.5


def test_augment_appends_the_mirror_image_and_mirroring_twice_is_the_identity() -> None:
    mirror = JointMirror.of(load_robot_config(Path("configs/robots/a1.toml")))
    env = type("Env", (), {"mirror": mirror})()
    obs = TensorDict({"policy": torch.randn(5, 48)}, batch_size=[5])
    actions = torch.randn(5, 12)
    both, acts = augment(env, obs, actions)
    assert both["policy"].shape == (10, 48) and acts.shape == (10, 12)
    torch.testing.assert_close(both["policy"][:5], obs["policy"])
    torch.testing.assert_close(mirror.observations(both["policy"][5:]), obs["policy"])
    torch.testing.assert_close(mirror.actions(acts[5:]), actions)
    # FR hip (index 0) and FL hip (3) swap and change sign; FR thigh (1) and FL thigh (4) swap only.
    torch.testing.assert_close(acts[5:, [0, 3, 1, 4]], torch.stack([-actions[:, 3], -actions[:, 0],
                                                                     actions[:, 4], actions[:, 1]], dim=1))


@pytest.mark.parametrize(("mirror", "message"), [
    (lambda c: {**c, "FR_hip_joint": "RR_hip_joint"}, "a joint's counterpart must have it as its own"),
    (lambda c: {k: v for k, v in c.items() if k != "FR_hip_joint"}, "expected every joint"),
])
def test_a_bad_mirror_is_refused(mirror, message: str) -> None:
    cfg = load_robot_config(Path("configs/robots/a1.toml"))
    bad = MirrorConfig(counterpart=mirror(dict(cfg.mirror.counterpart)), negated=cfg.mirror.negated)
    with pytest.raises(ValueError, match=re.escape(message)):
        dataclasses.replace(cfg, mirror=bad)


def test_a_mirror_that_breaks_the_default_pose_is_refused() -> None:
    cfg = load_robot_config(Path("configs/robots/a1.toml"))
    with pytest.raises(ValueError, match="the default pose is not its own mirror image"):
        dataclasses.replace(cfg, mirror=MirrorConfig(counterpart=cfg.mirror.counterpart, negated=()))


def test_symmetry_without_a_robot_mirror_is_refused(tmp_path: Path) -> None:
    robots = tmp_path / "robots"
    robots.mkdir()
    text = Path("configs/robots/a1.toml").read_text()
    (robots / "a1.toml").write_text(text[:text.index("\n# The left-right mirror")] + "\n")
    train_file = tmp_path / "train" / "a1.toml"
    train_file.parent.mkdir()
    symmetric = Path("configs/train/a1_flat.toml").read_text() + "\n[symmetry]\nuse_data_augmentation = true\n"
    train_file.write_text(symmetric)
    with pytest.raises(ConfigError, match=re.escape("has no [mirror] section")):
        load_train_config(train_file)


def test_a_run_with_symmetry_trains_on_mirrored_batches_and_logs_its_loss(tmp_path: Path) -> None:
    cfg = smoke_config(tmp_path, iterations=3)
    cfg = dataclasses.replace(cfg, symmetry=SymmetrySection(use_data_augmentation=True, use_mirror_loss=False))
    train(cfg, progress=False, echo=lambda s: None)
    lines = [json.loads(line) for line in (tmp_path / "progress.jsonl").open()]
    assert len(lines) == 3 and all(np.isfinite(ln["loss_symmetry"]) for ln in lines)
    written = json.loads((tmp_path / "config.json").read_text())
    assert written["algorithm"]["symmetry_cfg"]["data_augmentation_func"] == "deploy.training.symmetry:augment"
