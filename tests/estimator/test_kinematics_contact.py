"""Leg kinematics against MuJoCo's own model of the same URDF; torque-based contact detection."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from deploy.config import load_robot_config
from estimator.contact import ContactConfig, ContactDetector, foot_forces
from estimator.kinematics import LegKinematics
from sim_bridge.model import build_model, urdf_path

ROBOTS = Path(__file__).resolve().parents[2] / "configs" / "robots"


@pytest.fixture(scope="module")
def a1():
    rc = load_robot_config(ROBOTS / "a1.toml")
    kin = LegKinematics(urdf_path(rc.model.urdf_package, rc.model.urdf_file), rc.joint_names, rc.foot_names)
    return rc, kin, build_model(rc.model)


def test_foot_positions_match_mujoco_and_velocities_are_the_derivative(a1):
    rc, kin, built = a1
    data = mujoco.MjData(built.model)
    rng = np.random.default_rng(0)
    index = [built.joint_names.index(j) for j in rc.joint_names]
    for _ in range(5):
        q, dq = rng.uniform(-0.6, 0.6, 12), rng.normal(0.0, 2.0, 12)
        data.qpos[built.qpos_adr[index]] = q
        data.qpos[3:7] = rng.normal(size=4) / 2 + np.array([1, 0, 0, 0])
        data.qpos[3:7] /= np.linalg.norm(data.qpos[3:7])
        mujoco.mj_forward(built.model, data)
        rot = data.xmat[built.base_body_id].reshape(3, 3)
        legs = kin.evaluate(q, dq)
        for i, g in enumerate(built.foot_geom_ids):  # the A1's foot spheres sit at its foot frames
            expected = rot.T @ (data.geom_xpos[g] - data.xpos[built.base_body_id])
            np.testing.assert_allclose(legs.foot_pos[i], expected, atol=1e-9)
        h = 1e-7
        ahead = kin.evaluate(q + h * dq, dq)
        np.testing.assert_allclose((ahead.foot_pos - legs.foot_pos) / h, legs.foot_vel, atol=1e-4)


def test_joints_are_mapped_by_name_not_by_position(a1):
    rc, kin, _ = a1
    shuffled = tuple(reversed(rc.joint_names))
    other = LegKinematics(urdf_path(rc.model.urdf_package, rc.model.urdf_file), shuffled, rc.foot_names)
    q = np.linspace(-0.5, 0.5, 12)
    np.testing.assert_allclose(other.evaluate(q[::-1], q[::-1] * 0).foot_pos, kin.evaluate(q, q * 0).foot_pos)


def test_unknown_joint_or_foot_is_refused_with_its_name(a1):
    rc, _, _ = a1
    path = urdf_path(rc.model.urdf_package, rc.model.urdf_file)
    with pytest.raises(ValueError, match="FL_knee_joint"):
        LegKinematics(path, (*rc.joint_names[:-1], "FL_knee_joint"), rc.foot_names)
    with pytest.raises(ValueError, match="FL_toe"):
        LegKinematics(path, rc.joint_names, ("FL_toe", *rc.foot_names[1:]))


def test_foot_force_inverts_the_jacobian_transpose(a1):
    _, kin, _ = a1
    legs = kin.evaluate(np.zeros(12) + 0.4, np.zeros(12))
    force = np.array([[1.0, -2.0, 30.0]] * 4)
    tau = -np.einsum("fji,fj->fi", legs.jacobian, force)  # tau = -J^T f
    np.testing.assert_allclose(foot_forces(legs.jacobian, tau), force, atol=1e-9)


def test_contact_hysteresis_holds_between_the_thresholds():
    det = ContactDetector(ContactConfig(on_force_n=15.0, off_force_n=7.5), 1)
    seq = [20.0, 10.0, 8.0, 7.0, 10.0, 14.9, 15.1, np.nan, 5.0]
    got = [bool(det.update(np.array([f]))[0]) for f in seq]
    assert got == [True, True, True, False, False, False, True, True, False]


def test_contact_config_refuses_off_above_on():
    with pytest.raises(ValueError, match="off_force_n"):
        ContactConfig(on_force_n=10.0, off_force_n=20.0)


def test_a_stretched_leg_has_no_force_and_the_others_keep_theirs(a1):
    _, kin, _ = a1
    legs = kin.evaluate(np.zeros(12) + 0.4, np.zeros(12))
    jac = legs.jacobian.copy()
    jac[1, :, 2] = jac[1, :, 1]  # two parallel joint axes: singular
    tau = -np.einsum("fji,fj->fi", jac, np.array([[1.0, -2.0, 30.0]] * 4))
    forces = foot_forces(jac, tau)
    assert np.isnan(forces[1]).all()
    np.testing.assert_allclose(np.delete(forces, 1, axis=0), [[1.0, -2.0, 30.0]] * 3, atol=1e-9)
