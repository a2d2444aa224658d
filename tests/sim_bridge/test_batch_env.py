"""The batched training environment: shapes, a zero-action stand, the daemon's observation, pushes, resets."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest
import tomli_w

from deploy.contract import load_contract
from deploy.export import legged_gym_fields
from deploy.observation import ObservationBuilder
from sim_bridge.batch_env import BatchEnv, NoiseScales, RewardScales, TaskConfig, build_training_model
from sim_bridge.model import build_model
from tests.samples import A1_DEFAULTS
from tests.samples import A1_JOINTS as A1
from tests.sim_bridge.test_model import A1 as A1_SPEC

QUIET = TaskConfig(num_envs=8, noise=NoiseScales(enabled=False), push_robots=False, max_push_force_n=0.0,
                   randomize_friction=False, randomize_base_mass=False)
STILL = dataclasses.replace(QUIET, lin_vel_x=(0.0, 0.0), lin_vel_y=(0.0, 0.0), ang_vel_z=(0.0, 0.0))


def make(task: TaskConfig = QUIET, seed: int = 0) -> BatchEnv:
    return BatchEnv(A1_SPEC, A1, A1_DEFAULTS, task, seed)


def random_actions(env: BatchEnv, steps: int, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-0.5, 0.5, (env.num_envs, 12)) for _ in range(steps)]


def test_training_model_steps_bit_identically_to_the_daemons_model() -> None:
    daemon, (built, contact_adr) = build_model(A1_SPEC).model, build_training_model(A1_SPEC)
    train = built.model
    assert (train.nq, train.nv, train.nu, train.nbody) == (daemon.nq, daemon.nv, daemon.nu, daemon.nbody)
    assert train.ngeom < daemon.ngeom  # the geoms that cannot collide are gone
    assert len(contact_adr) == int(np.count_nonzero(daemon.geom_contype)) and built.sensor_adr == {}
    # from the spawn drop through contacts, PD on random targets and a base push: the same state to the bit
    rng = np.random.default_rng(4)
    datas = [mujoco.MjData(m) for m in (daemon, train)]
    adr = np.array([daemon.joint(j).qposadr[0] for j in A1])
    dof = np.array([daemon.joint(j).dofadr[0] for j in A1])
    act = np.array([daemon.actuator(j).id for j in A1])
    target = np.array([A1_DEFAULTS[j] for j in A1])
    for step in range(400):
        if step % 20 == 0:
            target = np.array([A1_DEFAULTS[j] for j in A1]) + rng.uniform(-0.3, 0.3, 12)
        push = rng.uniform(-20, 20, 3) if 200 <= step < 220 else np.zeros(3)
        for m, d in zip((daemon, train), datas, strict=True):
            d.ctrl[act] = np.clip(20.0 * (target - d.qpos[adr]) - 0.5 * d.qvel[dof], -33.5, 33.5)
            d.xfrc_applied[built.base_body_id, :3] = push
            mujoco.mj_step(m, d)
        np.testing.assert_array_equal(datas[1].qpos, datas[0].qpos, err_msg=f"step {step}")
        np.testing.assert_array_equal(datas[1].qvel, datas[0].qvel, err_msg=f"step {step}")
    assert datas[0].ncon >= 2  # it was standing on the floor, not falling through it


def test_observations_have_legged_gym_shape_and_are_finite() -> None:
    env = make(TaskConfig(num_envs=8), seed=3)
    obs = env.reset()
    assert obs.shape == (8, 48) and obs.dtype == np.float32 and np.isfinite(obs).all()
    assert (env.num_obs, env.num_actions, env.dt) == (48, 12, pytest.approx(0.02))
    obs, rew, done, info = env.step(np.zeros((8, 12)))
    assert obs.shape == (8, 48) and rew.shape == (8,) and done.dtype == bool and info["time_outs"].shape == (8,)


def test_a1_stands_for_2_s_with_zero_actions_and_zero_commands() -> None:
    env = make(dataclasses.replace(STILL, reset_base_vel=0.0))
    env.reset()
    for _ in range(100):
        _, rew, done, _ = env.step(np.zeros((8, 12)))
        assert not done.any() and np.isfinite(rew).all()
    assert (env.qpos[:, 2] > 0.15).all()  # kp 20 sags (field notes: to ~0.20 m over 20 s), but stays up
    assert (env.compute_observations()[:, 8] < -0.9).all()  # gravity mostly along -z: level
    assert all(np.isfinite(s).all() for s in env.episode_sums.values())
    assert env.episode_sums["tracking_lin_vel"].min() > 0.5  # standing still tracks a zero command


def test_observation_equals_the_daemons_observation_builder(tmp_path: Path) -> None:
    fields = legged_gym_fields(A1, A1_DEFAULTS, kp=20.0, kd=0.5, action_scale=0.25)
    fields["policy"]["file"] = "policy.pt"
    fields["golden"] = {"obs": [0.0] * 48, "action": [0.0] * 12}
    (tmp_path / "policy.pt").write_bytes(b"")
    (tmp_path / "policy.toml").write_text(tomli_w.dumps(fields))
    env = make()
    robot = env.built.joint_names  # model order, not the policy's
    builder = ObservationBuilder(load_contract(tmp_path / "policy.toml", robot, 0.02), robot)
    env.reset()
    for action in random_actions(env, 15):
        obs, _, done, _ = env.step(action)
    assert not done[0]
    qpos, qvel, b = env.qpos[0], env.qvel[0], env.built
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, qpos[3:7])
    builder.record_action(env.actions[0])
    expected = builder.build(base_lin_vel_body=rot.reshape(3, 3).T @ qvel[0:3], base_ang_vel_body=qvel[3:6],
                             base_quat_wxyz=qpos[3:7], command_vxvywz=env.commands[0], q=qpos[b.qpos_adr],
                             dq=qvel[b.dof_adr])
    np.testing.assert_allclose(obs[0], expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("push", ["velocity", "force"])
def test_a_pushed_env_moves(push: str) -> None:
    pushed = dataclasses.replace(STILL, push_robots=True, push_interval_s=0.1) if push == "velocity" else \
        dataclasses.replace(STILL, max_push_force_n=200.0, push_force_interval_s=0.1)
    xy = []
    for task in (STILL, pushed):
        env = make(task)
        env.reset()
        for _ in range(25):
            env.step(np.zeros((8, 12)))
        xy.append(env.qpos[:, 0:2].copy())
    moved = np.linalg.norm(xy[1] - xy[0], axis=1)
    assert np.median(moved) > 0.03, moved


@pytest.mark.parametrize("chain", [0.0, 1.0])
def test_chained_force_pushes_switch_with_no_gap(chain: float) -> None:
    task = dataclasses.replace(STILL, max_push_force_n=50.0, push_force_duration_s=(0.1, 0.1),
                               push_force_interval_s=0.2, push_force_chain=chain)
    env = make(task)
    env.reset()
    base = env.built.base_body_id
    forces = []
    for _ in range(40):  # 0.8 s: pushes of 5 policy steps, gaps of 5 to 15 when not chained
        env.step(np.zeros((8, 12)))
        forces.append(env.xfrc[:, base, :3].copy())
    pushed = np.linalg.norm(np.array(forces), axis=2) > 0  # (steps, envs)
    first = pushed.argmax(axis=0)
    assert pushed.any(axis=0).all() and (first < 16).all()
    gaps = [not pushed[f:, i].all() for i, f in enumerate(first)]
    if chain:  # pushed at every step from the first push on, by a new force every 5 steps
        assert not any(gaps)
        switched = np.linalg.norm(np.diff(np.array(forces)[:, 0], axis=0), axis=1) > 0
        assert switched.sum() >= 4
    else:
        assert all(gaps)


@pytest.mark.parametrize("cap", [0.0, 1.0])
def test_a_long_hold_earns_no_more_air_time_reward_than_the_cap(cap: float) -> None:
    env = make(dataclasses.replace(STILL, lin_vel_x=(0.5, 0.5), feet_air_time_max_s=cap))
    env.reset()
    for _ in range(25):  # 0.5 s on zero actions: the robots stand, rocking from foot to foot
        env.step(np.zeros((8, 12)))
    env.feet_air_time[:] = 2.0  # as if every foot had been held up 2 s: those on the floor touch down now
    env._compute_rewards(np.zeros(8, dtype=bool))
    held = 2.0 + env.dt
    # legged_gym's term is the air time past 0.5 s, per foot touching down; the cap stops it growing with the hold
    per_foot = (min(held, cap) if cap else held) - 0.5
    feet_down = env.step_inputs.feet_air_reward / per_foot
    np.testing.assert_allclose(feet_down, np.round(feet_down), atol=1e-9)
    assert feet_down.min() >= 1 and feet_down.max() <= 4


def test_a_done_env_is_reset_and_the_others_are_untouched() -> None:
    envs = [make(), make()]
    for env in envs:
        env.reset()
        for action in random_actions(env, 5):
            env.step(action)
    fallen = envs[1]
    q = fallen.qpos[2].copy()
    q[2], q[3:7] = 0.05, [0.0, 1.0, 0.0, 0.0]  # upside down on the floor: trunk contact
    fallen.qpos[2] = q
    fallen.batch.forward(np.array([2]))
    action = random_actions(fallen, 1, seed=9)[0]
    _, _, done_ref, _ = envs[0].step(action)
    _, _, done, info = fallen.step(action)
    assert not done_ref.any() and done.tolist() == [i == 2 for i in range(8)]
    assert not info["time_outs"].any() and all(len(v) == 1 for v in info["episode"].values())
    others = [i for i in range(8) if i != 2]
    np.testing.assert_array_equal(fallen.qpos[others], envs[0].qpos[others])
    np.testing.assert_array_equal(fallen.qvel[others], envs[0].qvel[others])
    assert fallen.episode_length[2] == 0 and fallen.qpos[2, 2] == pytest.approx(A1_SPEC.spawn_height_m)
    assert (fallen.episode_length[others] == 6).all()


def test_a_fall_costs_the_termination_penalty_past_the_positive_clip() -> None:
    scales = dataclasses.replace(RewardScales(), termination=-200.0)
    envs = [make(dataclasses.replace(QUIET, rewards=r)) for r in (RewardScales(), scales)]
    for env in envs:
        env.reset()
        for action in random_actions(env, 5):
            env.step(action)
        q = env.qpos[2].copy()
        q[2], q[3:7] = 0.05, [0.0, 1.0, 0.0, 0.0]  # upside down on the floor: trunk contact
        env.qpos[2] = q
        env.batch.forward(np.array([2]))
    action = random_actions(envs[0], 1, seed=9)[0]
    (_, plain, done, _), (_, penalised, _, info) = (env.step(action) for env in envs)
    assert done.tolist() == [i == 2 for i in range(8)] and (plain >= 0).all()
    # legged_gym adds it after the clip: the fall's step reward is below 0 by the whole penalty, the others unchanged
    expected = plain.copy()
    expected[2] += -200.0 * envs[1].dt
    np.testing.assert_allclose(penalised, expected, rtol=1e-12, atol=1e-12)
    assert info["terms"]["termination"].tolist() == [-200.0 * envs[1].dt if i == 2 else 0.0 for i in range(8)]


def test_same_seed_gives_identical_rollouts() -> None:
    task = TaskConfig(num_envs=8, push_interval_s=0.2, push_force_interval_s=0.1)
    runs = []
    for _ in range(2):
        env = make(task, seed=5)
        out = [env.reset()]
        for action in random_actions(env, 20):
            obs, rew, _, _ = env.step(action)
            out += [obs, rew]
        runs.append(out)
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_skipping_the_sensors_on_all_but_the_last_substep_changes_nothing() -> None:
    task = TaskConfig(num_envs=8, push_force_interval_s=0.1)
    every = make(task, seed=6)
    every._sensor_flags = (every._sensor_flags[1],) * 2  # the sensor stage on every substep
    skipping = make(task, seed=6)
    assert skipping._sensor_flags[0] != skipping._sensor_flags[1]
    contacts = 0
    for env in (every, skipping):
        env.reset()
    for action in random_actions(every, 60, seed=2):  # 1.2 s: the spawn drop, steps and pushes
        outs = [env.step(action) for env in (every, skipping)]
        for a, b in zip(outs[0][:3], outs[1][:3], strict=True):  # obs, rewards, dones
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(skipping.sensordata, every.sensordata)
        contacts += int(np.count_nonzero(every.sensordata[:, every._feet_adr]))
    assert contacts > 0  # the feet touched the floor, so the compared readings were not all zero


@pytest.mark.parametrize("below", [0.2, 0.0])
def test_short_xy_commands_become_zero_below_the_threshold(below: float) -> None:
    env = make(dataclasses.replace(QUIET, num_envs=2048, lin_vel_x=(-0.3, 0.3), lin_vel_y=(-0.3, 0.3),
                                   zero_command_below=below))
    env._resample_commands(np.arange(env.num_envs))
    norm = np.linalg.norm(env.commands[:, :2], axis=1)
    assert np.all((norm == 0) | (norm > below))
    # A disc of radius 0.2 is 35 % of this square: legged_gym's 0.2 zeroes that share, 0 keeps every short command
    zeroed = np.mean(norm == 0)
    assert 0.3 < zeroed < 0.4 if below else zeroed == 0 and 0.3 < np.mean(norm < 0.2) < 0.4
