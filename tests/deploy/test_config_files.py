"""No number in a config or contract file may be NaN or infinite: TOML writes both (`nan`, `inf`), and a range check
written as a comparison lets a NaN through (a NaN stand pose, gain or damping reaching the motors; an infinite
attack envelope). Each committed file of each kind, with each of its numbers in turn made `nan`, is refused at
load with the key named; one `inf` too."""

from __future__ import annotations

import copy
import math
import shutil
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from attacker.adversary_contract import load_adversary_contract
from bus.errors import LocokitError
from deploy.config import load_robot_config, load_run_config
from deploy.contract import load_contract
from deploy.training.adversary_config import load_adversary_config
from deploy.training.config import load_train_config
from deploy.training.robustify import load_robustify_config

ROOT = Path(__file__).resolve().parents[2]
A1_JOINTS = load_robot_config(ROOT / "configs/robots/a1.toml").joint_names
# keys whose value is a path relative to the file: made absolute, so the mutated copy can live in tmp_path
_PATH_KEYS = {"robot", "train_config", "policy", "adversary", "checkpoint", "run_dir", "export_dir", "file"}

FILES: dict[str, Callable[[Path], Any]] = {
    "configs/robots/a1.toml": load_robot_config,
    "configs/robots/anymal_c.toml": load_robot_config,
    "configs/a1_sim.toml": load_run_config,
    "configs/a1_hw.toml": load_run_config,
    "configs/train/a1_flat.toml": load_train_config,
    "configs/attack/a1_base_force.toml": load_adversary_config,
    "configs/robustify/a1_flat_700_push.toml": load_robustify_config,
    "configs/policies/a1_flat_700_push/policy.toml": lambda p: load_contract(p, A1_JOINTS, 0.02),
    "configs/adversaries/a1_flat_700_base_force/adversary.toml": load_adversary_contract,
}


def _numbers(value: Any, path: tuple = ()) -> Iterator[tuple]:
    """The path of every number (the first of each list of numbers)."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _numbers(v, (*path, k))
    elif isinstance(value, list):
        if value and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
            yield (*path, 0)
        else:
            for i, v in enumerate(value):
                yield from _numbers(v, (*path, i))
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield path


def _absolute(value: Any, base: Path) -> Any:
    if isinstance(value, dict):
        return {k: (str((base / v).resolve()) if k in _PATH_KEYS and isinstance(v, str) and v else _absolute(v, base))
                for k, v in value.items()}
    if isinstance(value, list):
        return [_absolute(v, base) for v in value]
    return value


def _with(doc: dict, path: tuple, number: float) -> dict:
    doc = copy.deepcopy(doc)
    at = doc
    for k in path[:-1]:
        at = at[k]
    at[path[-1]] = number
    return doc


def _key(path: tuple) -> str:
    return "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in path).lstrip(".")


@pytest.mark.parametrize("name", list(FILES))
def test_every_number_of_a_committed_file_made_nan_is_refused_naming_its_key(name, tmp_path):
    src = ROOT / name
    doc = _absolute(tomllib.loads(src.read_text()), src.parent)
    load = FILES[name]
    (tmp_path / "ok.toml").write_text(tomli_w.dumps(doc))
    load(tmp_path / "ok.toml")   # the copy itself loads: a refusal below is the number's
    paths = list(_numbers(doc))
    assert paths
    for i, path in enumerate(paths):
        for number in (math.nan, math.inf) if i == 0 else (math.nan,):
            bad = tmp_path / "bad.toml"
            bad.write_text(tomli_w.dumps(_with(doc, path, number)))
            with pytest.raises(LocokitError, match="expected finite numbers") as refused:
                load(bad)
            assert _key(path) in str(refused.value), (path, str(refused.value))


def test_a_contract_copy_is_refused_before_its_network_is_read(tmp_path):
    # the policy's default pose made NaN in a whole export copy (network beside it): refused at the contract
    export = tmp_path / "export"
    shutil.copytree(ROOT / "configs/policies/a1_flat_700_push", export)
    doc = tomllib.loads((export / "policy.toml").read_text())
    text = tomli_w.dumps(_with(doc, next(p for p in _numbers(doc) if "default_joint_angles" in map(str, p)), math.nan))
    (export / "policy.toml").write_text(text)
    with pytest.raises(LocokitError, match=r"default_joint_angles.*expected finite numbers"):
        load_contract(export / "policy.toml", A1_JOINTS, 0.02)


def _mutated(tmp_path: Path, name: str, edit: Callable[[dict], None]) -> Path:
    src = ROOT / name
    doc = _absolute(tomllib.loads(src.read_text()), src.parent)
    edit(doc)
    out = tmp_path / Path(name).name
    out.write_text(tomli_w.dumps(doc))
    return out


def _feet_twice(doc: dict) -> None:
    doc["foot_names"][1] = doc["foot_names"][0]
    doc["model"]["foot_links"][1] = doc["model"]["foot_links"][0]


def _no_motor_sim_bridge(doc: dict) -> None:
    doc["bridge"]["kind"] = "mujoco"
    del doc["can"]["motors"]["RL_calf_joint"]


def _weak_calf(doc: dict) -> None:
    doc["can"]["actuators"] = {"weak": {"p_max": 12.5, "v_max": 50.0, "kp_max": 500.0, "kd_max": 0.3, "t_max": 18.0}}
    doc["can"]["motors"]["FR_calf_joint"]["actuator"] = "weak"


# Wrong values that loaded and then crashed a run, failed every tick, or ran a robot that was not the one configured
# (found by fuzzing the committed files, 2026-12-25): each is refused at load now, naming the key.
@pytest.mark.parametrize("name, edit, message", [
    ("configs/robots/a1.toml", lambda d: d["sim"].update(command_timeout_s=0.0), "command_timeout_s: expected > 0"),
    ("configs/robots/a1.toml", lambda d: d["sim"].update(timeout_damping_kd=-2.0), "timeout_damping_kd"),
    ("configs/robots/a1.toml", lambda d: d["sim"].update(joint_pos_noise_std=-0.1), "joint_pos_noise_std"),
    ("configs/robots/a1.toml", _feet_twice, "foot_names: duplicates"),
    ("configs/a1_sim.toml", lambda d: d["daemon"].update(control_period_s=0.0123), "whole number"),
    ("configs/a1_sim.toml", lambda d: d["daemon"].update(control_period_s=0.002), "whole number"),
    ("configs/a1_hw.toml", lambda d: d["can"].update(firmware_timeout_s=0.001), "firmware_timeout_s"),
    ("configs/a1_hw.toml", lambda d: d["daemon"].update(control_period_s=0.01), "reply_timeout_s: expected at most"),
    ("configs/a1_hw.toml", _no_motor_sim_bridge, "RL_calf_joint"),
    ("configs/a1_sim.toml", lambda d: d.update(robot_id=""), r"a1_sim.toml: robot_id: expected a non-empty name"),
    # clipped by the CAN bridge in silence until 2026-12-25: the stand's kd 2 beyond a weak actuator's 0.3 x 2^2
    ("configs/a1_hw.toml", _weak_calf, r"\[stand\] kd 2 on FR_calf_joint: expected <= 1.2, the most its actuator"),
    # beyond the ±12.5 rad a motor can report (x gear_ratio 2): start-up accepted a saturated reading
    ("configs/a1_hw.toml", lambda d: d["can"]["motors"]["FR_hip_joint"].update(startup_range_rad=[-7.0, 7.0]),
     r"FR_hip_joint\] startup_range_rad: \[-7.0, 7.0\] rad is \[-14.00, 14.00\] rad at the motor"),
    # named "a1.toml.ModelSpec.physics_dt_s" until 2026-12-25
    ("configs/robots/a1.toml", lambda d: d["model"].update(physics_dt_s=-0.005),
     r"a1.toml.model: physics_dt_s: expected 0 < dt <= 0.1 s, got -0.005"),
    # a finetune that could screen no checkpoint (found only at its end until 2026-12-25)
    ("configs/robustify/a1_flat_700_push.toml", lambda d: d.update(select={"from_checkpoint": 5000}),
     r"from_checkpoint = 5000: expected at most 219"),
])
def test_a_config_the_run_could_not_honour_is_refused_at_load(name, edit, message, tmp_path):
    path = _mutated(tmp_path, name, edit)
    with pytest.raises(LocokitError, match=message):
        FILES[name](path)
