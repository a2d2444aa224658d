"""The policy contract: what loads, and every refusal with the words it uses."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from bus.errors import ContractError
from deploy.contract import load_contract
from deploy.export import legged_gym_fields
from tests.samples import A1_DEFAULTS
from tests.samples import A1_JOINTS as A1


def a1_fields() -> dict[str, Any]:
    fields = legged_gym_fields(A1, A1_DEFAULTS, kp=20.0, kd=0.5, action_scale=0.25)
    fields["policy"]["file"] = "policy.pt"
    fields["golden"] = {"obs": [0.0] * 48, "action": [0.0] * 12, "atol": 1e-5}
    return fields


def write(tmp_path: Path, fields: dict[str, Any], *, policy_file: str = "policy.pt") -> Path:
    (tmp_path / policy_file).write_bytes(b"")  # the contract only checks that the file exists
    path = tmp_path / "policy.toml"
    path.write_text(tomli_w.dumps(fields))
    return path


def load(tmp_path: Path, fields: dict[str, Any], robot: tuple[str, ...] = A1, period: float = 0.02):
    return load_contract(write(tmp_path, fields), robot, period)


def test_legged_gym_a1_contract_loads_in_policy_joint_order(tmp_path: Path) -> None:
    c = load(tmp_path, a1_fields())
    assert (c.obs_dim, c.num_actions, c.format) == (48, 12, "torchscript")
    assert c.policy_file == tmp_path / "policy.pt"
    assert [t.name for t in c.terms] == [
        "base_lin_vel", "base_ang_vel", "projected_gravity", "commands", "dof_pos", "dof_vel", "actions"
    ]
    assert [t.size for t in c.terms] == [3, 3, 3, 3, 12, 12, 12]
    np.testing.assert_array_equal(c.terms[3].scale, [2.0, 2.0, 0.25])
    np.testing.assert_array_equal(c.terms[5].scale, np.full(12, 0.05))
    np.testing.assert_array_equal(c.default_joint_angles[:6], [0.1, 0.8, -1.5, -0.1, 0.8, -1.5])
    np.testing.assert_array_equal(c.default_joint_angles[6:], [0.1, 1.0, -1.5, -0.1, 1.0, -1.5])
    np.testing.assert_array_equal(c.kp, np.full(12, 20.0))
    np.testing.assert_array_equal(c.kd, np.full(12, 0.5))
    assert (c.action_scale, c.action_clip, c.obs_clip, c.golden_atol) == (0.25, 100.0, 100.0, 1e-5)
    assert c.command_ranges == {"lin_vel_x": (-1.0, 1.0), "lin_vel_y": (-1.0, 1.0), "ang_vel_z": (-1.0, 1.0)}
    assert (c.history_length, c.history_layout, c.recurrent) == (1, "frame_major", False)
    assert c.golden_obs.dtype == np.float32 and c.golden_obs.shape == (48,)
    with pytest.raises(ValueError):
        c.default_joint_angles[0] = 1.0  # a loaded contract cannot be edited in place


def test_policy_order_differing_from_robot_order_keeps_arrays_in_policy_order(tmp_path: Path) -> None:
    fields = a1_fields()
    policy_order = list(reversed(A1))
    fields["policy"]["joint_names"] = policy_order
    fields["gains"]["kp"] = {name: float(i) for i, name in enumerate(A1)}
    c = load(tmp_path, fields)
    assert c.joint_names == tuple(policy_order)
    np.testing.assert_array_equal(c.kp, np.arange(12.0)[::-1])
    assert c.default_joint_angles[0] == A1_DEFAULTS["RR_calf_joint"]


def test_isaac_lab_term_names_are_aliases(tmp_path: Path) -> None:
    fields = a1_fields()
    names = ["base_lin_vel", "base_ang_vel", "projected_gravity", "velocity_commands", "joint_pos_rel",
             "joint_vel_rel", "last_action"]
    for term, name in zip(fields["observation"]["terms"], names, strict=True):
        term["name"] = name
    c = load(tmp_path, fields)
    assert [t.name for t in c.terms][3:] == ["commands", "dof_pos", "dof_vel", "actions"]


def test_history_multiplies_obs_dim_and_format_follows_suffix(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["observation"] |= {"history_length": 3, "history_layout": "term_major"}
    fields["golden"]["obs"] = [0.0] * 144
    fields["policy"]["file"] = "policy.onnx"
    path = write(tmp_path, fields, policy_file="policy.onnx")
    c = load_contract(path, A1, 0.02)
    assert (c.obs_dim, c.frame_size, c.history_layout, c.format) == (144, 48, "term_major", "onnx")


def test_explicit_format_and_recurrent_section(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["policy"] |= {"file": "actor.bin", "format": "onnx"}
    fields["recurrent"] = {"kind": "lstm"}
    c = load_contract(write(tmp_path, fields, policy_file="actor.bin"), A1, 0.02)
    assert (c.format, c.recurrent) == ("onnx", True)


def refused(tmp_path: Path, fields: dict[str, Any], match: str, **kwargs: Any) -> str:
    with pytest.raises(ContractError, match=match) as info:
        load(tmp_path, fields, **kwargs)
    assert str(tmp_path / "policy.toml") in str(info.value)  # every refusal names the contract file
    return str(info.value)


def test_missing_golden_action_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    del fields["golden"]["action"]
    refused(tmp_path, fields, r"\[golden\]: missing required field 'action'")


def test_missing_section_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    del fields["gains"]
    refused(tmp_path, fields, r"missing required section \[gains\]")


def test_unknown_observation_term_lists_the_valid_names(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["observation"]["terms"][0]["name"] = "height_scan"
    msg = refused(tmp_path, fields, r"terms\[0\] name: unknown observation term 'height_scan'; expected one of")
    assert "'base_lin_vel'" in msg and "'joint_pos_rel'" in msg


def test_term_size_mismatch_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["observation"]["terms"][4]["size"] = 10
    refused(tmp_path, fields, r"terms\[4\] size: term 'dof_pos' has 12 elements here, got size = 10")


def test_given_term_size_that_matches_is_accepted(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["observation"]["terms"][0]["size"] = 3
    assert load(tmp_path, fields).terms[0].size == 3


def test_scale_list_of_wrong_length_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["observation"]["terms"][3]["scale"] = [2.0, 2.0]
    refused(tmp_path, fields, r"terms\[3\] scale: expected a finite number or a list of 3 of them, got \[2.0, 2.0\]")


def test_joint_the_robot_does_not_have_lists_the_robot_joints(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["policy"]["joint_names"][0] = "FL_hip"
    msg = refused(tmp_path, fields, r"joint_names: \['FL_hip'\] not joints of the robot; it has")
    assert "'FL_hip_joint'" in msg and "'RR_calf_joint'" in msg


def test_robot_joint_missing_from_joint_names_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["policy"]["joint_names"].pop()
    refused(tmp_path, fields, r"joint_names: expected every robot joint, missing \['RR_calf_joint'\]")


def test_robot_joint_missing_from_default_joint_angles_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    del fields["default_joint_angles"]["FR_thigh_joint"]
    refused(tmp_path, fields, r"\[default_joint_angles\]: expected a value for every policy joint, "
                              r"missing \['FR_thigh_joint'\]")


def test_default_angle_for_unknown_joint_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["default_joint_angles"]["tail_joint"] = 0.0
    refused(tmp_path, fields, r"\[default_joint_angles\]: \['tail_joint'\] not in \[policy\] joint_names")


def test_duplicate_joints_are_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["policy"]["joint_names"][1] = "FL_hip_joint"
    refused(tmp_path, fields, r"joint_names: expected each joint once, got duplicates \['FL_hip_joint'\]")


def test_control_period_other_than_the_daemons_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["policy"]["control_period_s"] = 0.005
    refused(tmp_path, fields, r"control_period_s: expected 0.02 \(the daemon's\), got 0.005")


def test_golden_obs_of_wrong_length_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["golden"]["obs"] = [0.0] * 45
    refused(tmp_path, fields, r"\[golden\] obs: expected obs_dim = 48 x 1 = 48 values, got 45")


def test_golden_action_of_wrong_length_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["golden"]["action"] = [0.0] * 11
    refused(tmp_path, fields, r"\[golden\] action: expected 12 values, got 11")


def test_missing_policy_file_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, a1_fields())
    (tmp_path / "policy.pt").unlink()
    with pytest.raises(ContractError, match=r"\[policy\] file: expected a policy file at .*policy.pt, not found"):
        load_contract(path, A1, 0.02)
    (tmp_path / "policy.pt").mkdir()   # a folder where the file should be: "not found" too, until 2026-12-25
    with pytest.raises(ContractError, match=r"\[policy\] file: expected a policy file at .*policy.pt, a folder"):
        load_contract(path, A1, 0.02)


def test_unknown_policy_suffix_without_format_is_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["policy"]["file"] = "policy.bin"
    with pytest.raises(ContractError, match=r"\[policy\] file: expected a suffix in \['.pt', '.jit', '.onnx'\]"):
        load_contract(write(tmp_path, fields, policy_file="policy.bin"), A1, 0.02)


def test_unknown_key_and_section_are_refused(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["action"]["offset"] = 0.0
    refused(tmp_path, fields, r"\[action\]: unknown key\(s\) \['offset'\]")
    fields = a1_fields()
    fields["noise"] = {"dof_pos": 0.01}
    refused(tmp_path, fields, r"unknown section\(s\) \['noise'\]")


@pytest.mark.parametrize(
    ("section", "key", "value", "match"),
    [
        ("observation", "clip", 0.0, r"\[observation\]: clip: expected a finite number > 0, got 0.0"),
        ("observation", "history_length", 0, r"history_length: expected an integer >= 1, got 0"),
        ("observation", "history_layout", "time_major", r"history_layout: expected one of"),
        ("action", "clip", -1.0, r"\[action\]: clip: expected a finite number > 0"),
        ("commands", "lin_vel_x", [1.0, -1.0], r"lin_vel_x: expected \[low, high\] with low <= high"),
        ("gains", "kd", -0.5, r"\[gains\] kd: expected a number >= 0 or a table by joint name, got -0.5"),
        ("golden", "atol", 0.0, r"\[golden\]: atol: expected a finite number > 0"),
    ],
)
def test_out_of_range_values_are_refused(tmp_path: Path, section: str, key: str, value: Any, match: str) -> None:
    fields = copy.deepcopy(a1_fields())
    fields[section][key] = value
    refused(tmp_path, fields, match)


def test_negative_gain_for_one_joint_names_the_joint(tmp_path: Path) -> None:
    fields = a1_fields()
    fields["gains"]["kp"] = dict.fromkeys(A1, 20.0) | {"RL_thigh_joint": -1.0}
    refused(tmp_path, fields, r"\[gains\] kp.RL_thigh_joint: expected a finite number >= 0.0, got -1.0")


def test_unreadable_toml_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "policy.toml"
    path.write_text("[policy\n")
    with pytest.raises(ContractError, match=r"policy.toml: not valid TOML"):
        load_contract(path, A1, 0.02)
