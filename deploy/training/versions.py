"""The library versions a training run's weights depend on: saved in each checkpoint, printed on each card.

Training is chaotic in the physics' rounding. MuJoCo 4.0.1 and 4.2.0 step the same model to within 5e-8 over
200 policy steps, yet a run of millions of steps on each trains other weights. So a card's weights are made
again to the bit only with the versions it names.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib.metadata import version
from typing import Any

LIBRARIES = ("mujoco", "torch", "rsl-rl-lib", "numpy")
# What pyproject.toml pinned before checkpoints recorded their versions (2026-12-25): every earlier artefact.
PINNED_BEFORE = {"mujoco": "4.0.1", "torch": "2.13.0+cpu", "rsl-rl-lib": "5.5.1", "numpy": "2.4.6"}
_ROW = "| made with | "


def library_versions() -> dict[str, str]:
    return {name: version(name) for name in LIBRARIES}


def resumed_versions(before: Mapping[str, str] | None) -> dict[str, str]:
    """This run's versions, for a run resumed from a checkpoint made with `before` (None: not recorded).

    A library that changed across the resume reads "old, then new": neither alone made the weights."""
    before = before or {}
    out = {}
    for k, v in library_versions().items():
        b = before.get(k, "unrecorded")
        out[k] = b if b == v or b.endswith(f", then {v}") else f"{b}, then {v}"
    return out


def versions_row(infos: Mapping[str, Any]) -> str:
    """The card's row naming the versions the checkpoint was trained with."""
    made = infos.get("versions")
    if not made:
        pins = ", ".join(f"{k} {v}" for k, v in PINNED_BEFORE.items())
        return f"{_ROW}not recorded in the checkpoint (locokit pinned {pins} until 2026-12-25) |"
    return f"{_ROW}{', '.join(f'{k} {v}' for k, v in made.items())} (other versions train other weights) |"
