"""The policy contract: what an exported network expects and promises, read from a TOML file beside it.

It is checked against the robot it is about to drive (joint names, control period) before any network
is loaded, and every refusal names the file, the field, what was expected and what was got.
Every field is described in docs/policy-contract.md.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from bus.errors import ContractError
from bus.records import build_as, load_toml, require, table

# A bad contract is a ContractError to callers (the record builder's own is ConfigError).
_build = functools.partial(build_as, ContractError)
_section = functools.partial(table, error=ContractError)

Format = Literal["torchscript", "onnx"]
HistoryLayout = Literal["frame_major", "term_major"]

# Per-joint terms have one element per policy joint; the rest have a fixed size.
PER_JOINT = -1
TERM_SIZES: Mapping[str, int] = {"base_lin_vel": 3, "base_ang_vel": 3, "projected_gravity": 3, "commands": 3,
                                  "dof_pos": PER_JOINT, "dof_vel": PER_JOINT, "actions": PER_JOINT}
# Isaac Lab's names for the same quantities, so its term lists can be copied over verbatim.
TERM_ALIASES: Mapping[str, str] = {"velocity_commands": "commands", "joint_pos_rel": "dof_pos",
                                   "joint_vel_rel": "dof_vel", "last_action": "actions"}
SUFFIX_FORMATS: Mapping[str, Format] = {".pt": "torchscript", ".jit": "torchscript", ".onnx": "onnx"}
COMMAND_KEYS = ("lin_vel_x", "lin_vel_y", "ang_vel_z")
_SECTIONS = ("policy", "observation", "action", "default_joint_angles", "gains", "commands", "golden", "recurrent")
_PERIOD_TOL_S = 1e-9


@dataclass(frozen=True, slots=True)
class ObservationTerm:
    """One observation term: its canonical name, element count and per-element scale."""

    name: str
    size: int
    scale: np.ndarray  # (size,) float64, read-only


@dataclass(frozen=True, slots=True)
class PolicyContract:
    """A validated contract. Per-joint arrays are in the policy's joint order (`joint_names`)."""

    path: Path
    policy_file: Path
    format: Format
    control_period_s: float
    joint_names: tuple[str, ...]
    terms: tuple[ObservationTerm, ...]
    obs_clip: float
    history_length: int
    history_layout: HistoryLayout
    action_scale: float
    action_clip: float
    default_joint_angles: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    command_ranges: dict[str, tuple[float, float]]
    golden_obs: np.ndarray  # (obs_dim,) float32
    golden_action: np.ndarray  # (num_actions,) float64
    golden_atol: float
    recurrent: bool

    @property
    def frame_size(self) -> int:  # one tick's elements, before history stacking
        return sum(t.size for t in self.terms)

    @property
    def obs_dim(self) -> int:
        return self.frame_size * self.history_length

    @property
    def num_actions(self) -> int:
        return len(self.joint_names)


# The TOML sections that `build` checks field by field; scalar-or-list and scalar-or-table
# values (term scales, gains) are checked by hand below.


@dataclass(frozen=True, slots=True)
class _PolicySection:
    file: str
    control_period_s: float
    joint_names: tuple[str, ...]
    format: Format | None = None

    def __post_init__(self) -> None:
        require(self.control_period_s > 0, "control_period_s", "a period > 0 s", self.control_period_s)


@dataclass(frozen=True, slots=True)
class _ObservationSection:
    clip: float
    history_length: int = 1
    history_layout: HistoryLayout = "frame_major"

    def __post_init__(self) -> None:
        require(math.isfinite(self.clip) and self.clip > 0, "clip", "a finite number > 0", self.clip)
        require(self.history_length >= 1, "history_length", "an integer >= 1", self.history_length)


@dataclass(frozen=True, slots=True)
class _TermSection:
    name: str
    size: int | None = None


@dataclass(frozen=True, slots=True)
class _ActionSection:
    scale: float
    clip: float

    def __post_init__(self) -> None:
        require(math.isfinite(self.scale), "scale", "a finite number", self.scale)
        require(math.isfinite(self.clip) and self.clip > 0, "clip", "a finite number > 0", self.clip)


@dataclass(frozen=True, slots=True)
class _GoldenSection:
    obs: tuple[float, ...]
    action: tuple[float, ...]
    atol: float = 1e-5

    def __post_init__(self) -> None:
        require(math.isfinite(self.atol) and self.atol > 0, "atol", "a finite number > 0", self.atol)


@dataclass(frozen=True, slots=True)
class _CommandsSection:
    lin_vel_x: tuple[float, ...]
    lin_vel_y: tuple[float, ...]
    ang_vel_z: tuple[float, ...]

    def __post_init__(self) -> None:
        for key in COMMAND_KEYS:
            pair = getattr(self, key)
            require(len(pair) == 2 and pair[0] <= pair[1], key, "[low, high] with low <= high", list(pair))


@dataclass(frozen=True, slots=True)
class _RecurrentSection:
    kind: str


def term_size(name: str, num_joints: int) -> int:
    """Size of a (canonical or alias) term for a policy with `num_joints` joints."""
    size = TERM_SIZES[TERM_ALIASES.get(name, name)]
    return num_joints if size == PER_JOINT else size




def _readonly(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def _check_joints(where: str, joint_names: tuple[str, ...], robot: Sequence[str]) -> None:
    if dups := sorted({n for n in joint_names if joint_names.count(n) > 1}):
        raise ContractError(f"{where} [policy] joint_names: expected each joint once, got duplicates {dups}")
    if unknown := [n for n in joint_names if n not in robot]:
        raise ContractError(f"{where} [policy] joint_names: {unknown} not joints of the robot; it has {list(robot)}")
    if missing := [n for n in robot if n not in joint_names]:
        raise ContractError(f"{where} [policy] joint_names: expected every robot joint, missing {missing}")


def _per_joint(value: Any, joint_names: tuple[str, ...], where: str, gain: bool) -> np.ndarray:
    """A float per policy joint from a table keyed by joint name or, for a gain, one number for all."""
    low = 0.0 if gain else -math.inf  # a negative gain would push a joint away from its target
    if gain and _is_number(value) and value >= 0:
        value = dict.fromkeys(joint_names, value)
    if not isinstance(value, Mapping):
        raise ContractError(f"{where}: expected {'a number >= 0 or ' * gain}a table by joint name, got {value!r}")
    if unknown := [k for k in value if k not in joint_names]:
        raise ContractError(f"{where}: {unknown} not in [policy] joint_names {list(joint_names)}")
    if missing := [n for n in joint_names if n not in value]:
        raise ContractError(f"{where}: expected a value for every policy joint, missing {missing}")
    for name in joint_names:
        if not (_is_number(value[name]) and value[name] >= low):
            raise ContractError(f"{where}.{name}: expected a finite number >= {low}, got {value[name]!r}")
    return _readonly(np.array([float(value[n]) for n in joint_names]))


def _terms(obs: Mapping[str, Any], num_joints: int, where: str) -> tuple[ObservationTerm, ...]:
    if "terms" not in obs:
        raise ContractError(f"{where} [observation]: missing required field 'terms'")
    raw = obs["terms"]
    if not isinstance(raw, list) or not raw:
        raise ContractError(f"{where} [observation] terms: expected a non-empty list of tables, got {raw!r}")
    valid = sorted([*TERM_SIZES, *TERM_ALIASES])
    terms: list[ObservationTerm] = []
    for i, entry in enumerate(raw):
        at = f"{where} [observation] terms[{i}]"
        if not isinstance(entry, Mapping) or "scale" not in entry:
            raise ContractError(f"{at}: missing required field 'scale' (expected a table with name and scale)")
        spec: _TermSection = _build(_TermSection, {k: v for k, v in entry.items() if k != "scale"}, at)
        if spec.name not in valid:
            raise ContractError(f"{at} name: unknown observation term {spec.name!r}; expected one of {valid}")
        name = TERM_ALIASES.get(spec.name, spec.name)
        if any(t.name == name for t in terms):
            raise ContractError(f"{at} name: term {name!r} appears twice")
        size = term_size(name, num_joints)
        if spec.size is not None and spec.size != size:
            raise ContractError(f"{at} size: term {spec.name!r} has {size} elements here, got size = {spec.size}")
        terms.append(ObservationTerm(name, size, _scale(entry["scale"], size, f"{at} scale")))
    return tuple(terms)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _scale(value: Any, size: int, where: str) -> np.ndarray:
    values = value if isinstance(value, list) else [value] * size
    if len(values) != size or not all(_is_number(v) for v in values):
        raise ContractError(f"{where}: expected a finite number or a list of {size} of them, got {value!r}")
    return _readonly(np.array(values, dtype=np.float64))


def load_contract(path: Path, robot_joint_names: Sequence[str], control_period_s: float) -> PolicyContract:
    """Read and validate a contract for a robot with these joints, run every `control_period_s`."""
    path = Path(path)
    where = str(path)  # every message starts with the contract file
    doc = load_toml(path, "contract", ContractError)
    if unknown := [k for k in doc if k not in _SECTIONS]:
        raise ContractError(f"{where}: unknown section(s) {unknown}; expected some of {list(_SECTIONS)}")
    pol: _PolicySection = _build(_PolicySection, _section(doc, "policy", where), f"{where} [policy]")
    _check_joints(where, pol.joint_names, robot_joint_names)
    if abs(pol.control_period_s - control_period_s) > _PERIOD_TOL_S:
        got = pol.control_period_s
        raise ContractError(f"{where} [policy] control_period_s: expected {control_period_s} (the daemon's), got {got}")
    policy_file = path.parent / pol.file
    fmt = pol.format or SUFFIX_FORMATS.get(policy_file.suffix)
    if fmt is None:
        raise ContractError(f"{where} [policy] file: expected a suffix in {list(SUFFIX_FORMATS)}, got {pol.file!r}")
    if not policy_file.is_file():
        found = "a folder" if policy_file.is_dir() else "not found"
        raise ContractError(f"{where} [policy] file: expected a policy file at {policy_file}, {found}")
    obs = _section(doc, "observation", where)
    # `terms` mixes scalar-or-list scales, so it is checked by `_terms`, the rest by `build`.
    rest = {k: v for k, v in obs.items() if k != "terms"}
    obs_spec: _ObservationSection = _build(_ObservationSection, rest, f"{where} [observation]")
    terms = _terms(obs, len(pol.joint_names), where)
    act: _ActionSection = _build(_ActionSection, _section(doc, "action", where), f"{where} [action]")
    angles = _section(doc, "default_joint_angles", where)
    defaults = _per_joint(angles, pol.joint_names, f"{where} [default_joint_angles]", gain=False)
    gains = _section(doc, "gains", where)
    if sorted(gains) != ["kd", "kp"]:
        raise ContractError(f"{where} [gains]: expected exactly the fields 'kd' and 'kp', got {sorted(gains)}")
    kp, kd = (_per_joint(gains[k], pol.joint_names, f"{where} [gains] {k}", gain=True) for k in ("kp", "kd"))
    cmd: _CommandsSection = _build(_CommandsSection, _section(doc, "commands", where), f"{where} [commands]")
    gold: _GoldenSection = _build(_GoldenSection, _section(doc, "golden", where), f"{where} [golden]")
    frame, num_actions = sum(t.size for t in terms), len(pol.joint_names)
    if len(gold.obs) != (obs_dim := frame * obs_spec.history_length):
        got = len(gold.obs)
        raise ContractError(f"{where} [golden] obs: expected obs_dim = {frame} x {obs_spec.history_length} = {obs_dim}"
                            f" values, got {got}")
    if len(gold.action) != num_actions:
        raise ContractError(f"{where} [golden] action: expected {num_actions} values, got {len(gold.action)}")
    if "recurrent" in doc:
        _build(_RecurrentSection, _section(doc, "recurrent", where), f"{where} [recurrent]")

    return PolicyContract(
        path=path, policy_file=policy_file, format=fmt, control_period_s=pol.control_period_s,
        joint_names=pol.joint_names, terms=terms, obs_clip=obs_spec.clip, history_length=obs_spec.history_length,
        history_layout=obs_spec.history_layout, action_scale=act.scale, action_clip=act.clip,
        default_joint_angles=defaults, kp=kp, kd=kd,
        command_ranges={k: tuple(getattr(cmd, k)) for k in COMMAND_KEYS},
        golden_obs=_readonly(np.array(gold.obs, dtype=np.float32)),
        golden_action=_readonly(np.array(gold.action, dtype=np.float64)),
        golden_atol=gold.atol, recurrent="recurrent" in doc,
    )
