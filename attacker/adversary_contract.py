"""The adversary contract: what a learned adversary observes, what its outputs drive, and how often.

A TOML file beside the TorchScript file (docs/attacks.md, "The adversary contract"). Simpler than
the policy's: no gains or joint targets, and outputs are named attack components, each in
[-1, 1] and scaled by the envelope's limit at run time, so one file serves any envelope. Every
refusal is a ContractError that names the file, the key, what was expected and what was got.
Pure: reading and checking only; the network is loaded by `attacker.adversary`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bus.errors import ContractError
from bus.records import build_as, load_toml, require, table

# A bad contract is a ContractError to callers (the record builder's own is ConfigError).
_build = functools.partial(build_as, ContractError)
_section = functools.partial(table, error=ContractError)

PER_JOINT, PER_OUTPUT = -1, -2
# Observation vocabulary: name -> size (per joint of [adversary] joint_names, or per output).
TERM_SIZES: Mapping[str, int] = {
    "base_lin_vel": 3,        # estimate, base frame, m/s
    "base_ang_vel": 3,        # estimate, base frame, rad/s
    "projected_gravity": 3,   # unit gravity in the base frame, from the estimated orientation
    "commands": 3,            # the operator's twist vx, vy, wz (before the attack)
    "heading": 2,             # cos, sin of the estimated yaw: where the world-frame forces point for the robot
    "dof_pos": PER_JOINT,     # joint positions, rad (subtract defaults with `offset`)
    "dof_vel": PER_JOINT,     # joint velocities, rad/s
    "last_output": PER_OUTPUT,  # the adversary's own previous output, clipped to [-1, 1]
}
_AXES = ("x", "y", "z")
# Output vocabulary: name -> (space, index into AttackVector.flat()). The base force has no z: the
# envelope does not allow one. Foot rows follow the robot's foot order (AttackFrame.foot_forces).
OUTPUTS: Mapping[str, tuple[str, int]] = {
    "command_vx": ("command", 0), "command_vy": ("command", 1), "command_wz": ("command", 2),
    "orientation_roll": ("observation", 3), "orientation_pitch": ("observation", 4),
    "orientation_yaw": ("observation", 5),
    "base_force_x": ("perturbation", 6), "base_force_y": ("perturbation", 7),
    **{f"foot_force_{i}_{a}": ("perturbation", 9 + 3 * i + j) for i in range(4) for j, a in enumerate(_AXES)},
}
_SECTIONS = ("adversary", "observation", "golden")
_SPACE_ORDER = ("command", "observation", "perturbation")


@dataclass(frozen=True, slots=True)
class AdversaryTerm:
    """One observation term: obs = clip((value - offset) * scale)."""

    name: str
    size: int
    scale: np.ndarray    # (size,)
    offset: np.ndarray   # (size,)


@dataclass(frozen=True, slots=True)
class AdversaryContract:
    path: Path
    file: Path
    rate_hz: float
    outputs: tuple[str, ...]
    output_index: np.ndarray      # (n_outputs,) positions in AttackVector.flat()
    spaces: tuple[str, ...]
    joint_names: tuple[str, ...]
    terms: tuple[AdversaryTerm, ...]
    obs_clip: float
    golden_obs: np.ndarray        # (obs_dim,) float32
    golden_output: np.ndarray     # (n_outputs,) raw network output
    golden_atol: float

    @property
    def obs_dim(self) -> int:
        return sum(t.size for t in self.terms)




@dataclass(frozen=True, slots=True)
class _AdversarySection:
    file: str
    rate_hz: float
    outputs: tuple[str, ...]
    joint_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        require(math.isfinite(self.rate_hz) and self.rate_hz > 0, "rate_hz", "a rate > 0 Hz", self.rate_hz)


@dataclass(frozen=True, slots=True)
class _ObservationHead:
    clip: float

    def __post_init__(self) -> None:
        require(math.isfinite(self.clip) and self.clip > 0, "clip", "a finite number > 0", self.clip)


@dataclass(frozen=True, slots=True)
class _TermHead:
    name: str
    size: int | None = None


@dataclass(frozen=True, slots=True)
class _GoldenSection:
    obs: tuple[float, ...]
    output: tuple[float, ...]
    atol: float = 1e-5

    def __post_init__(self) -> None:
        require(math.isfinite(self.atol) and self.atol > 0, "atol", "a finite number > 0", self.atol)




def _numbers(value: Any, size: int, where: str) -> np.ndarray:
    values = value if isinstance(value, list) else [value] * size
    ok = len(values) == size and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                     for v in values)
    if not ok:
        raise ContractError(f"{where}: expected a finite number or a list of {size} of them, got {value!r}")
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


def _outputs(names: tuple[str, ...], where: str) -> np.ndarray:
    if not names:
        raise ContractError(f"{where} [adversary] outputs: expected at least one of {sorted(OUTPUTS)}, got []")
    for i, name in enumerate(names):
        if name not in OUTPUTS:
            raise ContractError(f"{where} [adversary] outputs[{i}]: unknown output {name!r}; "
                                f"expected one of {sorted(OUTPUTS)}")
    if dups := sorted({n for n in names if names.count(n) > 1}):
        raise ContractError(f"{where} [adversary] outputs: expected each output once, got duplicates {dups}")
    return np.array([OUTPUTS[n][1] for n in names], dtype=np.intp)


def _terms(obs: Mapping[str, Any], adv: _AdversarySection, where: str) -> tuple[AdversaryTerm, ...]:
    raw = obs.get("terms")
    if not isinstance(raw, list) or not raw:
        got = "nothing" if raw is None else repr(raw)
        raise ContractError(f"{where} [observation] terms: expected a non-empty list of tables, got {got}")
    terms: list[AdversaryTerm] = []
    for i, entry in enumerate(raw):
        at = f"{where} [observation] terms[{i}]"
        if not isinstance(entry, Mapping) or "scale" not in entry:
            raise ContractError(f"{at}: missing required field 'scale' (expected a table with name and scale)")
        head: _TermHead = _build(_TermHead, {k: v for k, v in entry.items() if k not in ("scale", "offset")}, at)
        if head.name not in TERM_SIZES:
            raise ContractError(f"{at} name: unknown observation term {head.name!r}; "
                                f"expected one of {sorted(TERM_SIZES)}")
        if any(t.name == head.name for t in terms):
            raise ContractError(f"{at} name: term {head.name!r} appears twice")
        size = TERM_SIZES[head.name]
        if size == PER_JOINT and not adv.joint_names:
            raise ContractError(f"{at} name: term {head.name!r} needs [adversary] joint_names (its order), got none")
        size = len(adv.joint_names) if size == PER_JOINT else len(adv.outputs) if size == PER_OUTPUT else size
        if head.size is not None and head.size != size:
            raise ContractError(f"{at} size: term {head.name!r} has {size} elements here, got size = {head.size}")
        terms.append(AdversaryTerm(head.name, size, _numbers(entry["scale"], size, f"{at} scale"),
                                   _numbers(entry.get("offset", 0.0), size, f"{at} offset")))
    return tuple(terms)


def observation_from_table(observation: Mapping[str, Any], outputs: tuple[str, ...], joint_names: tuple[str, ...],
                           where: str) -> tuple[float, tuple[AdversaryTerm, ...]]:
    """The clip and terms of an [observation]-shaped table (a contract's, or an adversary training config's),
    checked by the contract's rules: a finite clip > 0, no keys but clip and terms, each term known and sized."""
    _outputs(outputs, where)
    adv = _AdversarySection(file="", rate_hz=1.0, outputs=tuple(outputs), joint_names=tuple(joint_names))
    return _observation_head(observation, where).clip, _terms(observation, adv, where)


def _observation_head(obs: Mapping[str, Any], where: str) -> _ObservationHead:
    return _build(_ObservationHead, {k: v for k, v in obs.items() if k != "terms"}, f"{where} [observation]")


def output_indices(outputs: tuple[str, ...], where: str) -> np.ndarray:
    """Positions of the named outputs in AttackVector.flat(); unknown or repeated names are refused."""
    return _outputs(tuple(outputs), where)


def load_adversary_contract(path: Path | str) -> AdversaryContract:
    """Read and check a contract; the network file must exist (it is loaded by `attacker.adversary`)."""
    path = Path(path)
    where = str(path)
    doc = load_toml(path, "adversary contract", ContractError)
    if unknown := [k for k in doc if k not in _SECTIONS]:
        raise ContractError(f"{where}: unknown section(s) {unknown}; expected some of {list(_SECTIONS)}")
    adv: _AdversarySection = _build(_AdversarySection, _section(doc, "adversary", where), f"{where} [adversary]")
    if dups := sorted({n for n in adv.joint_names if adv.joint_names.count(n) > 1}):
        raise ContractError(f"{where} [adversary] joint_names: expected each joint once, got duplicates {dups}")
    index = _outputs(adv.outputs, where)
    file = path.parent / adv.file
    if not file.is_file():
        found = "a folder" if file.is_dir() else "not found"
        raise ContractError(f"{where} [adversary] file: expected a TorchScript file at {file}, {found}")
    obs = _section(doc, "observation", where)
    head = _observation_head(obs, where)
    terms = _terms(obs, adv, where)
    gold: _GoldenSection = _build(_GoldenSection, _section(doc, "golden", where), f"{where} [golden]")
    obs_dim = sum(t.size for t in terms)
    if len(gold.obs) != obs_dim:
        raise ContractError(f"{where} [golden] obs: expected {obs_dim} values (the terms' sizes), got {len(gold.obs)}")
    if len(gold.output) != len(adv.outputs):
        raise ContractError(f"{where} [golden] output: expected {len(adv.outputs)} values (one per output), "
                            f"got {len(gold.output)}")
    index.setflags(write=False)
    driven = {OUTPUTS[n][0] for n in adv.outputs}
    return AdversaryContract(
        path=path, file=file, rate_hz=adv.rate_hz, outputs=adv.outputs, output_index=index,
        spaces=tuple(s for s in _SPACE_ORDER if s in driven), joint_names=adv.joint_names, terms=terms,
        obs_clip=head.clip, golden_obs=np.array(gold.obs, dtype=np.float32),
        golden_output=np.array(gold.output, dtype=np.float64), golden_atol=gold.atol,
    )
