"""The observation builder against hand-computed observations."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from bus.quaternion import projected_gravity
from deploy.contract import PolicyContract, load_contract
from deploy.export import legged_gym_fields
from deploy.observation import ObservationBuilder
from tests.samples import A1_DEFAULTS
from tests.samples import A1_JOINTS as A1

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def contract(tmp_path: Path, robot: tuple[str, ...] = A1, action_clip: float = 100.0, **observation: Any
             ) -> PolicyContract:
    fields = legged_gym_fields(A1, A1_DEFAULTS, kp=20.0, kd=0.5, action_scale=0.25)
    fields["action"]["clip"] = action_clip
    fields["policy"]["file"] = "policy.pt"
    fields["observation"] |= observation
    frame = sum({"dof_pos": 12, "dof_vel": 12, "actions": 12}.get(t["name"], 3) for t in fields["observation"]["terms"])
    fields["golden"] = {"obs": [0.0] * frame * fields["observation"]["history_length"], "action": [0.0] * 12}
    (tmp_path / "policy.pt").write_bytes(b"")
    (tmp_path / "policy.toml").write_text(tomli_w.dumps(fields))
    return load_contract(tmp_path / "policy.toml", robot, 0.02)


def state(**overrides: Any) -> dict[str, np.ndarray]:
    values = {
        "base_lin_vel_body": np.array([0.5, -0.2, 0.1]),
        "base_ang_vel_body": np.array([1.0, 2.0, -4.0]),
        "base_quat_wxyz": IDENTITY,
        "command_vxvywz": np.array([0.5, 0.2, 0.4]),
        "q": np.array([A1_DEFAULTS[n] for n in A1]) + 0.01 * np.arange(12),
        "dq": np.arange(12.0),
    }
    return values | overrides


def test_legged_gym_terms_come_in_order_with_their_scales(tmp_path: Path) -> None:
    builder = ObservationBuilder(contract(tmp_path), A1)
    obs = builder.build(**state())
    assert obs.dtype == np.float32 and obs.shape == (48,)
    expected = np.concatenate([
        [1.0, -0.4, 0.2],  # base_lin_vel x 2.0
        [0.25, 0.5, -1.0],  # base_ang_vel x 0.25
        [0.0, 0.0, -1.0],  # gravity of a level base
        [1.0, 0.4, 0.1],  # commands x (2.0, 2.0, 0.25)
        0.01 * np.arange(12),  # q - default
        0.05 * np.arange(12),  # dq x 0.05
        np.zeros(12),  # no action yet
    ])
    np.testing.assert_allclose(obs, expected.astype(np.float32), rtol=0, atol=1e-7)


def test_robot_joint_order_is_mapped_to_policy_order_by_name(tmp_path: Path) -> None:
    robot = tuple(sorted(A1))  # alphabetical: FL_calf, FL_hip, FL_thigh, FR_calf, ...
    builder = ObservationBuilder(contract(tmp_path, robot=robot), robot)
    q_policy = np.array([A1_DEFAULTS[n] for n in A1]) + 0.01 * np.arange(12)
    dq_policy = np.arange(12.0)
    to_robot = [A1.index(n) for n in robot]
    obs = builder.build(**state(q=q_policy[to_robot], dq=dq_policy[to_robot]))
    np.testing.assert_allclose(obs[12:24], 0.01 * np.arange(12), atol=1e-7)
    np.testing.assert_allclose(obs[24:36], 0.05 * np.arange(12), atol=1e-7)

    action = np.arange(12.0)  # policy order
    targets = builder.joint_targets(action)
    for i, name in enumerate(robot):
        assert targets[i] == pytest.approx(A1_DEFAULTS[name] + 0.25 * A1.index(name))
    np.testing.assert_array_equal(builder.to_robot_order(np.arange(12.0)), to_robot)


def test_projected_gravity_of_a_90_degree_roll_is_along_minus_y() -> None:
    # Rolled +90° about x, the base's +y axis points up, so gravity (down) is along the base's -y.
    half = math.sqrt(0.5)
    np.testing.assert_allclose(projected_gravity([half, half, 0.0, 0.0]), [0.0, -1.0, 0.0], atol=1e-12)
    # Pitched +90° about y, the nose (+x) points down: gravity is along the base's +x.
    np.testing.assert_allclose(projected_gravity([half, 0.0, half, 0.0]), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(projected_gravity(IDENTITY), [0.0, 0.0, -1.0])


def test_projected_gravity_matches_the_rotation_matrix() -> None:
    roll, pitch, yaw = 0.3, -0.5, 1.2
    cr, sr, cp, sp, cy, sy = (f(a / 2) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    quat = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]
    rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(projected_gravity(quat), (rz @ ry @ rx).T @ [0, 0, -1], atol=1e-12)


def test_scaled_values_are_clipped_and_nan_is_kept(tmp_path: Path) -> None:
    builder = ObservationBuilder(contract(tmp_path, clip=1.5), A1)
    obs = builder.build(**state(base_lin_vel_body=np.array([10.0, -10.0, 0.5]),
                                base_ang_vel_body=np.array([np.nan, 0.0, 0.0])))
    np.testing.assert_array_equal(obs[:3], [1.5, -1.5, 1.0])
    assert np.isnan(obs[3])  # a fault stays visible: never clipped or zeroed


def test_actions_term_carries_the_last_recorded_action_clipped(tmp_path: Path) -> None:
    builder = ObservationBuilder(contract(tmp_path, action_clip=0.5), A1)  # tighter than legged_gym's 100
    builder.record_action(np.linspace(-1.0, 1.0, 12))
    obs = builder.build(**state())
    np.testing.assert_allclose(obs[36:48], np.clip(np.linspace(-1.0, 1.0, 12), -0.5, 0.5), atol=1e-7)
    builder.reset()
    np.testing.assert_array_equal(builder.build(**state())[36:48], np.zeros(12))


def test_frame_major_history_is_oldest_first_and_starts_filled(tmp_path: Path) -> None:
    terms = [{"name": "base_lin_vel", "scale": 1.0}, {"name": "commands", "scale": 1.0}]
    builder = ObservationBuilder(contract(tmp_path, terms=terms, history_length=3), A1)

    def frame(k: float) -> dict[str, np.ndarray]:
        return state(base_lin_vel_body=np.full(3, k), command_vxvywz=np.full(3, -k))

    np.testing.assert_array_equal(builder.build(**frame(1)), [1, 1, 1, -1, -1, -1] * 3)
    builder.build(**frame(2))
    oldest_to_newest = [1] * 3 + [-1] * 3 + [2] * 3 + [-2] * 3 + [3] * 3 + [-3] * 3
    np.testing.assert_array_equal(builder.build(**frame(3)), oldest_to_newest)
    np.testing.assert_array_equal(builder.build(**frame(4))[:6], [2, 2, 2, -2, -2, -2])
    builder.reset()
    np.testing.assert_array_equal(builder.build(**frame(9)), [9, 9, 9, -9, -9, -9] * 3)


def test_term_major_history_keeps_each_terms_frames_together(tmp_path: Path) -> None:
    terms = [{"name": "base_lin_vel", "scale": 1.0}, {"name": "commands", "scale": 1.0}]
    builder = ObservationBuilder(contract(tmp_path, terms=terms, history_length=3, history_layout="term_major"), A1)
    for k in (1, 2, 3):
        obs = builder.build(**state(base_lin_vel_body=np.full(3, k), command_vxvywz=np.full(3, -k)))
    np.testing.assert_array_equal(obs, [1] * 3 + [2] * 3 + [3] * 3 + [-1] * 3 + [-2] * 3 + [-3] * 3)


def test_build_returns_a_fresh_array(tmp_path: Path) -> None:
    builder = ObservationBuilder(contract(tmp_path, history_length=2), A1)
    first = builder.build(**state())
    first += 1000.0  # an observation attack offsets the returned array in place
    second = builder.build(**state())
    np.testing.assert_array_equal(second[:48], second[48:])


def test_joint_targets_clip_and_scale_the_action(tmp_path: Path) -> None:
    builder = ObservationBuilder(contract(tmp_path, action_clip=2.0), A1)
    action = np.array([4.0, -4.0] + [1.0] * 10)
    expected = np.array([A1_DEFAULTS[n] for n in A1]) + 0.25 * np.clip(action, -2.0, 2.0)
    np.testing.assert_allclose(builder.joint_targets(action), expected)


def test_wrong_joint_count_is_refused(tmp_path: Path) -> None:
    builder = ObservationBuilder(contract(tmp_path), A1)
    with pytest.raises(ValueError, match=r"q and dq: expected shape \(12,\)"):
        builder.build(**state(q=np.zeros(11)))


def test_tilt_is_the_angle_of_the_base_z_axis_from_vertical():
    from bus.quaternion import tilt_rad

    assert tilt_rad([1.0, 0.0, 0.0, 0.0]) == 0.0
    half = np.sqrt(0.5)
    assert np.isclose(tilt_rad([half, half, 0.0, 0.0]), np.pi / 2)    # 90° roll
    assert np.isclose(tilt_rad([half, 0.0, 0.0, half]), 0.0)          # yaw is not tilt
    assert np.isclose(tilt_rad([0.0, 1.0, 0.0, 0.0]), np.pi)          # upside down
