"""The estimator's compiled kernels against the libraries whose results they replace, and their edge cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from bus.messages import SensorFrame
from deploy.config import load_run_config
from deploy.stack import make_estimator
from estimator import kernels
from estimator.ekf import FilterNoise, LegOdometryEKF

A1 = Path(__file__).resolve().parents[2] / "configs" / "a1_sim.toml"


@pytest.mark.parametrize("angle", [0.0, 1e-8, 5e-5, 1e-4, 2e-4, 0.05, 1.0, 3.1])
def test_exp3_is_pinocchios_on_both_sides_of_its_taylor_threshold(angle):
    rng = np.random.default_rng(int(angle * 1e9) % 1000)
    axis = rng.normal(size=3)
    v = axis / np.linalg.norm(axis) * angle
    np.testing.assert_allclose(np.reshape(kernels.exp3(*v), (3, 3)), pin.exp3(v), atol=1e-15)
    rot = pin.exp3(rng.normal(size=3))
    np.testing.assert_allclose(kernels.rotate_by(rot, *v), rot @ pin.exp3(v), atol=1e-15)


def test_quat_to_matrix_normalises_as_pinocchio_does():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4) * rng.uniform(0.5, 2.0)   # not unit
        expected = pin.Quaternion(*q).normalized().toRotationMatrix()
        np.testing.assert_allclose(kernels.quat_to_matrix(q), expected, atol=1e-15)


def test_a_singular_innovation_covariance_is_refused_by_the_gate_not_raised():
    ekf = LegOdometryEKF(FilterNoise())
    m = ekf.measurement_buffer(4)
    ekf.kf.P = np.zeros((15, 15))
    m.r[:] = 0.0   # S = H 0 H^T + 0: singular
    m.residual[:] = 0.1
    m.offered[:] = [True, False, False, False, True]
    nis = ekf.block_nis(m)
    assert np.isinf(nis[0]) and np.isnan(nis[1])
    accept = np.zeros(5, dtype=bool)
    rows, _, gated, legs, used = kernels.gate(m.offered, nis, m.dims, m.residual, 4, 16.27, 0.1, accept)
    assert rows == 0 and not accept[0] and gated >= 1 and legs == 1 and used == 0


def test_three_standing_feet_outvote_a_fourth_inside_the_gate():
    ekf = LegOdometryEKF(FilterNoise())
    m = ekf.measurement_buffer(4)
    m.offered[:] = [True, True, True, True, False]
    m.residual[:4] = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01], [0.5, 0.0, 0.0]]   # foot 3 slips
    nis = np.zeros(5)   # all well inside the NIS gate
    accept = np.zeros(5, dtype=bool)
    rows, _, gated, legs, used = kernels.gate(m.offered, nis, m.dims, m.residual, 4, 16.27, 0.1, accept)
    assert accept.tolist() == [True, True, True, False, False]
    assert (rows, gated, legs, used) == (9, 1, 4, 3)


def test_frames_of_other_dtypes_are_estimated_as_float64():
    """The kernels take float64 only: a frame built with float32 or integer arrays is converted, not refused
    with a dispatch error the daemon would have to damp on."""
    cfg = load_run_config(A1, estimator="ekf")
    names = cfg.robot.joint_names
    q0 = np.array([cfg.robot.default_joint_angles[j] for j in names])

    def frame(i, dtype):
        return SensorFrame(t=0.02 * i, tick=i, imu_quat=np.array([1, 0, 0, 0], dtype=dtype),
                           gyro=np.zeros(3, dtype=dtype), accel=np.array([0, 0, 9.81]).astype(dtype),
                           joint_names=names, q=q0.astype(dtype), dq=np.zeros(len(names), dtype=dtype),
                           tau=np.full(len(names), 2.0).astype(dtype))

    out = {}
    for dtype in (np.float64, np.float32):
        est = make_estimator(cfg)
        for i in range(5):
            e = est.update(frame(i, dtype))
        out[dtype] = e
    est = make_estimator(cfg)
    est.update(frame(0, np.int64))   # integer arrays: converted too
    assert est.update(frame(1, np.int64)).rejected == 0
    np.testing.assert_allclose(out[np.float32].base_lin_vel_world, out[np.float64].base_lin_vel_world, atol=1e-5)
    assert out[np.float32].rejected == 0
