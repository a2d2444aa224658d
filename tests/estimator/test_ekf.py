"""The ekf estimator in the daemon against MuJoCo's ground truth, with the sim's IMU noise and bias on."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from bus import topics
from bus.messages import Event, GroundTruth, SensorFrame, StateEstimate
from bus.quaternion import from_matrix as matrix_to_quat
from deploy.config import load_run_config
from deploy.daemon import Daemon
from deploy.estimator_eval import TARGETS, accuracy_run, rpy, walk_run
from deploy.stack import build_stack, make_estimator
from estimator.ekf import FilterNoise, LegOdometryEKF

A1 = Path(__file__).resolve().parents[2] / "configs" / "a1_sim.toml"
ANYMAL_C = A1.with_name("anymal_c_sim.toml")


@pytest.fixture(scope="module")
def cfg():
    c = load_run_config(A1, estimator="ekf")
    assert c.robot.sim.imu_noise.enabled and c.robot.sim.imu_noise.gyro_bias_std > 0
    return c


def _with_health(cfg, **health):
    est = cfg.robot.estimator
    est = dataclasses.replace(est, health=dataclasses.replace(est.health, **health))
    return dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, estimator=est))


class _Standing:
    """A lockstep daemon session holding stand, with the state and truth streams."""

    def __init__(self, cfg, seed=0):
        self.stack = build_stack(cfg, lockstep=True, seed=seed)
        self.daemon = Daemon(cfg, self.stack, target_mode="stand")
        tr = self.stack.transport
        self.state = tr.subscribe(topics.key(cfg.robot_id, "state"), StateEstimate, "all")
        self.truth = tr.subscribe(topics.key(cfg.robot_id, "truth"), GroundTruth, "all")

    def run(self, seconds):
        self.daemon.run(seconds)
        return self.state.take(), self.truth.take()

    def close(self):
        self.stack.close()


def test_stationary_robot_converges(cfg):
    s = _Standing(cfg)
    try:
        s.run(10.0)
        est, truth = s.run(1.0)
        e, t = est[-1], truth[-1]
        imu = s.stack.bridge._imu
        assert np.abs(e.base_lin_vel_world - t.base_lin_vel_world).max() < 0.01
        tilt_err = np.degrees(np.abs(rpy(np.array([e.base_quat])) - rpy(np.array([t.base_quat])))[0, :2])
        assert tilt_err.max() < 0.2
        # the gyro bias, drawn at 0.005 rad/s per axis, is learnt from the legs (z too: the feet see yaw)
        assert np.abs(e.gyro_bias - imu.gyro_bias).max() < 0.2 * np.abs(imu.gyro_bias).max()
        assert e.healthy and e.foot_contact.all() and e.velocity_std.max() < 0.05
    finally:
        s.close()


def _slip(cfg, force_n=30.0):
    """Stand, then make the FL foot frictionless and push it sideways for 1 s; max |v error| per axis."""
    s = _Standing(cfg)
    try:
        s.run(4.0)
        b = s.stack.bridge
        g = int(b.built.foot_geom_ids[0])
        b.model.geom_friction[g] = 0.0
        b.model.geom_priority[g] = 2  # above the floor's, so this foot's friction (0) is the contact's
        p0 = b.data.geom_xpos[g].copy()
        b.apply_wrench(b.model.body(int(b.model.geom_bodyid[g])).name, np.array([0.0, force_n, 0.0]), np.zeros(3))
        est, truth = s.run(1.0)
        slid = np.linalg.norm(b.data.geom_xpos[g] - p0)
        err = np.array([np.abs(e.base_lin_vel_world - t.base_lin_vel_world) for e, t in zip(est, truth, strict=True)])
        return slid, err.max(axis=0), sum(e.gated for e in est), all(e.healthy for e in est)
    finally:
        s.close()


def test_slipping_foot_is_gated_rather_than_corrupting_the_velocity(cfg):
    slid, err, gated, healthy = _slip(cfg)
    assert slid > 0.05  # the foot really slides
    assert gated > 5 and healthy
    assert err.max() < 0.06
    # the same slip with every gate open: the sliding foot drags the estimate
    _, err_open, gated_open, _ = _slip(_with_health(cfg, gate_nis=1000.0, agreement_mps=5.0))   # as open as load allows
    assert gated_open == 0
    assert err_open.max() > 2 * err.max()


def _frames(cfg, seconds, seed=0):
    stack = build_stack(cfg, lockstep=True, seed=seed)
    try:
        frames = stack.transport.subscribe(topics.key(cfg.robot_id, "sensors"), SensorFrame, "all")
        Daemon(cfg, stack, target_mode="walk", twist=(0.4, 0.0, 0.0)).run(seconds)
        return frames.take()
    finally:
        stack.close()


def test_non_finite_measurements_are_refused_without_poisoning_the_state(cfg):
    frames = _frames(cfg, 4.0)
    clean, dirty = make_estimator(cfg), make_estimator(cfg)
    bad = {100: "gyro", 101: "q", 102: "imu_quat", 103: "tau", 104: "accel"}
    last_clean = last_dirty = None
    for k, f in enumerate(frames):
        last_clean = clean.update(f)
        if k in bad:
            value = getattr(f, bad[k]).copy()
            value[1] = np.nan if k % 2 else np.inf
            f = dataclasses.replace(f, **{bad[k]: value})
        last_dirty = dirty.update(f)
        assert np.all(np.isfinite(last_dirty.base_lin_vel_world)) and np.all(np.isfinite(last_dirty.base_quat))
        assert last_dirty.healthy
    assert last_dirty.rejected == len(bad) and last_clean.rejected == 0
    # five refused inputs out of 200 ticks leave the estimate where the clean one is
    np.testing.assert_allclose(last_dirty.base_lin_vel_world, last_clean.base_lin_vel_world, atol=0.02)


# Found by fuzzing (2026-12-25): each left the estimate frozen or absurd while it said it was healthy.

def test_a_frame_stamped_far_ahead_costs_one_frame_not_every_later_one(cfg):
    frames = _frames(cfg, 4.0)
    clean, dirty = make_estimator(cfg), make_estimator(cfg)
    for k, f in enumerate(frames):
        a = clean.update(f)
        b = dirty.update(dataclasses.replace(f, t=f.t + 100.0) if k == 100 else f)
    # every frame after the bad one was skipped (t < t + 100), the estimate frozen and "healthy", until now
    assert b.healthy and b.rejected == 1
    np.testing.assert_allclose(b.base_lin_vel_world, a.base_lin_vel_world, atol=0.05)


@pytest.mark.parametrize("bad", ["t_nan", "accel_huge_once", "accel_huge_always"])
def test_frames_that_cannot_advance_the_filter_make_it_unhealthy_and_never_raise(cfg, bad):
    est = make_estimator(cfg)
    out = []
    for k, f in enumerate(_frames(cfg, 3.0)):
        if k >= 100 and bad == "t_nan":
            f = dataclasses.replace(f, t=float("nan"))
        if (k == 100 and bad == "accel_huge_once") or (k >= 100 and bad == "accel_huge_always"):
            f = dataclasses.replace(f, accel=np.array([1e18 if bad == "accel_huge_once" else 1e200, 0.0, 9.8]))
        out.append(est.update(f))   # never raises: a wild sample leaves the filter lost, and it says so
    assert out[99].healthy and not out[-1].healthy
    last = out[-1]
    assert np.all(np.isfinite(last.base_lin_vel_world)) and np.all(last.velocity_std >= 0)
    assert est.diagnosis()


def test_a_step_the_filter_cannot_take_is_rolled_back_and_the_next_frames_step_on(cfg):
    # The fuzzer's 1e18 m/s^2 sample made the update's covariance singular, and every later update raised
    # LinAlgError out of the daemon's tick; here the update raises once, as it did there.
    clean, dirty = make_estimator(cfg), make_estimator(cfg)
    real, calls = dirty.filter.update, []

    def singular_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 100:
            raise np.linalg.LinAlgError("Singular matrix")
        return real(*args, **kwargs)

    dirty.filter.update = singular_once
    for f in _frames(cfg, 3.0):
        a, b = clean.update(f), dirty.update(f)
    assert len(calls) > 100
    assert b.healthy and b.rejected == 1 and a.rejected == 0
    np.testing.assert_allclose(b.base_lin_vel_world, a.base_lin_vel_world, atol=0.02)


def test_legs_that_contradict_the_imu_make_it_unhealthy_and_the_daemon_damps(cfg):
    stack = build_stack(cfg, lockstep=True, seed=0)
    try:
        events = stack.transport.subscribe(topics.key(cfg.robot_id, "events"), Event, "all")
        daemon = Daemon(cfg, stack, target_mode="stand")
        daemon.run(3.0)
        read = stack.bridge.read

        def lying_encoders():  # every joint reports 3 rad/s more than it turns: the legs "run" at metres per second
            f = read()
            return dataclasses.replace(f, dq=f.dq + 3.0)

        stack.bridge.read = lying_encoders
        daemon.run(1.0)
        trips = [e for e in events.take() if e.kind == "trip"]
        assert [e.rule for e in trips] == ["estimator"]
        assert "gate" in trips[0].detail
        assert daemon.mode == "damp"
        assert trips[0].t - 3.0 <= cfg.robot.estimator.health.gate_timeout_s + 0.1
    finally:
        stack.close()


def test_estimator_figures_reproduce_from_a_fixed_seed(cfg):
    a = accuracy_run(cfg, duration_s=6.0, segment_s=3.0, seed=7)
    b = accuracy_run(cfg, duration_s=6.0, segment_s=3.0, seed=7)
    assert a == b
    assert a != accuracy_run(cfg, duration_s=6.0, segment_s=3.0, seed=8)


@pytest.fixture(scope="module", params=[A1, ANYMAL_C], ids=["a1", "anymal_c"])
def run_cfg(request):
    """Each sim run config as written: both walk on the ekf by default (docs/estimator.md)."""
    c = load_run_config(request.param)
    assert c.daemon.estimator == "ekf"
    return c


def test_sixty_seconds_of_mixed_commands_meet_the_accuracy_targets(run_cfg):
    r = accuracy_run(run_cfg, duration_s=60.0, segment_s=5.0, seed=0)
    assert not r["fell"] and r["tripped"] == ""
    assert r["duration_s"] > 59.0 and r["distance_m"] > 20.0
    over = {k: r[k] for k, target in TARGETS.items() if not r[k] <= target}
    assert not over, f"over target: {over}"


def test_the_default_policy_walks_on_the_estimate(run_cfg):
    r = walk_run(run_cfg, command=(0.4, 0.0, 0.0), duration_s=60.0)
    assert not r["fell"] and r["tripped"] == ""
    assert r["speed_error"] <= 0.05


def test_estimator_choice_and_bad_estimator_config_are_refused_before_the_robot_moves(tmp_path):
    from bus.errors import ConfigError

    assert load_run_config(A1, estimator="truth").daemon.estimator == "truth"
    with pytest.raises(ConfigError, match="--estimator"):
        load_run_config(A1, estimator="kalman")
    robot = (A1.parent / "robots" / "a1.toml").read_text()
    bad = tmp_path / "robots"
    bad.mkdir()
    assert "off_force_n = 10.0" in robot
    (bad / "a1.toml").write_text(robot.replace("off_force_n = 10.0", "off_force_n = 70.0"))
    run = tmp_path / "run.toml"
    text = A1.read_text()
    assert 'policy = "policies/' in text
    run.write_text(text.replace('policy = "policies/', 'policy = "" # '))
    with pytest.raises(ConfigError, match="off_force_n"):
        load_run_config(run)
    # values that turn a health check off, or a max_dt_s below the tick that starves it (loaded until 2026-12-25)
    for extra, message in (("max_dt_s = 1e-12", r"max_dt_s = 1e-12: expected at least the control period"),
                           ("gate_timeout_s = 1e12", r"gate_timeout_s: expected a finite value > 0 and <= 5"),
                           ("max_velocity_std = 1e12", r"max_velocity_std: expected a finite value > 0 and <= 5")):
        (bad / "a1.toml").write_text(robot + f"\n[estimator.health]\n{extra}\n")
        with pytest.raises(ConfigError, match=message):
            load_run_config(run)



# -- the filter's closed forms against numpy's general ones ---------------------------------------------

def _filter_with_prior(noise: FilterNoise, rng: np.random.Generator) -> LegOdometryEKF:
    ekf = LegOdometryEKF(noise)
    a = rng.normal(size=(15, 15))
    ekf.kf.P = a @ a.T * 1e-3 + np.eye(15) * 1e-4
    ekf.rot = pin.exp3(rng.normal(size=3))
    ekf.vel = rng.normal(size=3)
    return ekf


@pytest.mark.parametrize("yaw_std", [0.02, 0.0])
def test_block_nis_is_each_slots_innovation_against_its_own_covariance(yaw_std):
    rng = np.random.default_rng(0)
    ekf = _filter_with_prior(FilterNoise(attitude_yaw_std=yaw_std), rng)
    m = ekf.measurement_buffer(4)
    ekf.fill_legs(m, rng.normal(size=(4, 3)) * 0.3, rng.normal(size=(4, 3)), rng.normal(size=3),
                  np.array([True, False, True, True]))
    ekf.fill_attitude(m, pin.exp3(rng.normal(size=3) * 0.05) @ ekf.rot)
    s = m.h @ ekf.kf.P @ m.h.transpose(0, 2, 1) + m.r[:, :, None] * np.eye(3)
    expected = [y @ np.linalg.solve(si, y) if o else np.nan for si, y, o in zip(s, m.residual, m.offered, strict=True)]
    np.testing.assert_allclose(ekf.block_nis(m), expected, rtol=1e-12)  # the foot in swing: nan


def test_filter_inverse_is_numpys_and_refuses_a_singular_matrix():
    inv = LegOdometryEKF(FilterNoise()).kf.inv
    a = np.random.default_rng(1).normal(size=(9, 9))
    spd, indefinite = a @ a.T + np.eye(9), a + a.T  # the second takes the LU path
    for s in (spd, indefinite):
        np.testing.assert_allclose(inv(s), np.linalg.inv(s), rtol=1e-10, atol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        inv(np.ones((6, 6)))


def test_matrix_to_quat_is_pinocchios_on_every_branch():
    rng = np.random.default_rng(2)
    # small turns (positive trace), and half turns about each axis (its diagonal entry is the largest)
    turns = [rng.normal(size=3) * 0.3 for _ in range(5)] + [np.pi * axis + 0.1 * rng.normal(size=3)
                                                           for axis in np.eye(3)]
    for v in turns:
        r = pin.exp3(v)
        x, y, z, w = pin.Quaternion(r).coeffs()
        np.testing.assert_allclose(matrix_to_quat(r), np.array([w, x, y, z]) * (1 if w >= 0 else -1), atol=1e-15)
