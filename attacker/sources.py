"""Attack sources: what proposes an attack each tick, and the registry that names them.

A source proposes a raw `AttackVector`; whoever applies it (the daemon) clamps and rate-limits it
with the envelope of its own config. Sources are sized by the envelope's limits they are built
with, so `st3`'s "maximum push" is the robot's maximum, and they propose within them unless an
option says otherwise. Time `t` is the source's own: seconds since the attack was armed, 0 at the
first `propose` after `reset`. All randomness comes from the generator given to `reset`.

The paper's standard tests (docs/attacks.md), on the base, in the horizontal plane, magnitude
U(0, max) and direction U(-pi, pi) unless said otherwise:
  st1  one random push, held for the whole episode
  st2  a new random push every 2 s (0.5 Hz), held until the next
  st3  a push of maximum magnitude in a new random direction every 2 s
  st4  a random impact held 0.2 s, then zero until the next one 2 s after the last
"""

from __future__ import annotations

import importlib
import inspect
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from attacker.envelope import AttackVector, EnvelopeConfig
from attacker.observation import AttackObservation
from bus.errors import ConfigError

# Frozen registry: name -> "module:Class". A module is imported only when its source is chosen.
SOURCES: dict[str, str] = {
    "st1": "attacker.sources:ConstantPush",
    "st2": "attacker.sources:RandomPushes",
    "st3": "attacker.sources:MaximumPushes",
    "st4": "attacker.sources:Impacts",
    "constant": "attacker.sources:Constant",
    "sinusoid": "attacker.sources:Sinusoid",
    "replay": "attacker.replay:Replay",
    "learned": "attacker.adversary:LearnedAdversary",
}
# A schedule boundary that falls on a tick must count as reached despite float sums of periods.
_EPS_S = 1e-6


class AttackSource(Protocol):
    """Proposes one attack per call. Built as `cls(limits, period_s=..., **options)`."""

    name: str                    # its registry name
    spaces: tuple[str, ...]      # which of "command", "observation", "perturbation" it drives
    observes: bool               # whether `propose` uses the observation (the caller may pass None if not)

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new episode: the next `propose` is at t = 0."""
        ...

    def propose(self, t: float, obs: AttackObservation | None) -> AttackVector:
        """The raw attack at `t` s since arming; the daemon clips it."""
        ...


def parse_options(pairs: Sequence[str]) -> dict[str, str]:
    """`["base_force=0,20,0", "freq_hz=1"]` -> {"base_force": "0,20,0", "freq_hz": "1"}; the source parses values."""
    options: dict[str, str] = {}
    for pair in pairs:
        name, eq, value = pair.partition("=")
        if not eq or not name.strip():
            raise ConfigError(f"--set: expected name=value, got {pair!r}")
        if name.strip() in options:
            raise ConfigError(f"--set: {name.strip()!r} given twice ({options[name.strip()]!r} and {value.strip()!r})")
        options[name.strip()] = value.strip()
    return options


def resolve_source(name: str) -> type:
    if name not in SOURCES:
        raise ConfigError(f"attack source: expected one of {sorted(SOURCES)}, got {name!r}")
    module, _, attr = SOURCES[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def source_options(name: str) -> list[str]:
    """The option names a source takes (its keyword-only constructor arguments besides period_s)."""
    params = inspect.signature(resolve_source(name)).parameters.values()
    return [p.name for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name != "period_s"]


def adversary_spec(spec: str) -> str | None:
    """The contract a `--attack PATH` names (an adversary's .toml, or its .pt with the .toml beside it), else None."""
    path = Path(spec)
    if path.suffix not in (".toml", ".pt"):
        return None
    contract = path.with_suffix(".toml")
    if not contract.is_file():
        raise ConfigError(f"attack {spec!r}: expected a source name ({', '.join(sorted(SOURCES))}) or a learned "
                          f"adversary's contract; no such file {contract}")
    return str(contract)


def make_source(spec: str, limits: EnvelopeConfig, *, period_s: float, joint_names: Sequence[str] | None = None,
                **options: Any) -> AttackSource:
    """Build the source named `spec` (or the learned adversary whose file `spec` is), sized by `limits`,
    proposing every `period_s` s. With the robot's `joint_names`, a source made for another robot (a learned
    adversary's contract naming joints the robot lacks) is refused here, before the robot moves."""
    if (contract := adversary_spec(spec)) is not None:
        if "contract" in options:
            raise ConfigError(f"attack {spec!r}: the adversary is named by the path; drop the contract option")
        spec, options = "learned", {**options, "contract": contract}
    cls = resolve_source(spec)
    valid = source_options(spec)
    if unknown := sorted(k for k in options if k not in valid):
        raise ConfigError(f"attack source {spec!r}: unknown option(s) {unknown}; expected some of {valid}")
    if not (math.isfinite(period_s) and period_s > 0):
        raise ConfigError(f"attack source {spec!r}: period_s: expected > 0 s, got {period_s}")
    try:
        source = cls(limits, period_s=period_s, **options)
    except ValueError as exc:  # option values; a ContractError (learned) passes through as it is
        raise ConfigError(f"attack source {spec!r}: {exc}") from None
    if joint_names is not None and hasattr(source, "check_joints"):
        source.check_joints(tuple(joint_names))
    return source


def as_float(value: Any, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return out


def as_vector(value: Any, sizes: Sequence[int], name: str) -> np.ndarray:
    """A float vector from "1,2,3", a number or a sequence; its length must be one of `sizes`."""
    items = [v for v in value.replace(" ", "").split(",") if v] if isinstance(value, str) else value
    values = np.atleast_1d(np.asarray([as_float(v, name) for v in np.ravel(np.asarray(items, dtype=object))]))
    if values.size not in sizes:
        raise ValueError(f"{name}: expected {' or '.join(map(str, sizes))} comma-separated numbers, got {value!r}")
    return values


def _fields_vector(values: Mapping[str, Any]) -> AttackVector:
    """An AttackVector from the options constant and sinusoid share (absent fields are zero)."""
    vec = AttackVector()
    if values.get("command") is not None:
        vec.command = as_vector(values["command"], (3,), "command")
    if values.get("orientation_error") is not None and values.get("orientation_error_deg") is not None:
        raise ValueError("give orientation_error (rad) or orientation_error_deg, not both")
    if values.get("orientation_error") is not None:
        vec.orientation_error = as_vector(values["orientation_error"], (3,), "orientation_error")
    if values.get("orientation_error_deg") is not None:
        vec.orientation_error = np.radians(as_vector(values["orientation_error_deg"], (3,), "orientation_error_deg"))
    if values.get("base_force") is not None:
        vec.base_force = as_vector(values["base_force"], (3,), "base_force")
    if values.get("foot_forces") is not None:  # three values: the same force on every foot
        forces = as_vector(values["foot_forces"], (3, 12), "foot_forces")
        vec.foot_forces = np.broadcast_to(forces.reshape(-1, 3), (4, 3)).copy()
    return vec


def spaces_of(vec: AttackVector) -> tuple[str, ...]:
    """The spaces in which `vec` is non-zero."""
    driven = {"command": np.any(vec.command), "observation": np.any(vec.orientation_error),
              "perturbation": np.any(vec.base_force) or np.any(vec.foot_forces)}
    return tuple(s for s, on in driven.items() if on)


class _Pushes:
    """Horizontal pushes on the base: a new one every `interval_s`, held `hold_s` (inf: until the next).

    Push k is the k-th draw from the generator (magnitude, then direction), made the first time it
    is needed, so what is proposed at t does not depend on how often `propose` was called before.
    """

    name = ""
    spaces = ("perturbation",)
    observes = False

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, interval_s: float, hold_s: float,
                 full_magnitude: bool) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s: expected > 0 s, got {interval_s}")
        if hold_s == interval_s and not interval_s >= period_s - _EPS_S:   # st2, st3: held to the next push
            raise ValueError(f"interval_s: expected at least one proposal period ({period_s} s), got {interval_s}")
        # a hold shorter than one proposal period could fall between two proposals and never be sent
        if not period_s - _EPS_S <= hold_s <= interval_s:
            raise ValueError(f"hold_s: expected period_s ({period_s}) <= hold_s <= interval_s ({interval_s}), "
                             f"got {hold_s}")
        self.max_n = limits.base_force_max_n
        self.interval_s, self.hold_s, self.full_magnitude = interval_s, hold_s, full_magnitude
        self._rng: np.random.Generator | None = None
        self._pushes: list[np.ndarray] = []

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._pushes = []

    def _push(self, k: int) -> np.ndarray:
        if self._rng is None:
            raise RuntimeError(f"{self.name}: propose() before reset(rng)")
        while len(self._pushes) <= k:
            magnitude = self.max_n if self.full_magnitude else self._rng.uniform(0.0, self.max_n)
            angle = self._rng.uniform(-math.pi, math.pi)
            self._pushes.append(np.array([magnitude * math.cos(angle), magnitude * math.sin(angle), 0.0]))
        return self._pushes[k]

    def propose(self, t: float, obs: AttackObservation | None) -> AttackVector:
        if math.isinf(self.interval_s):
            k, phase = 0, t
        else:
            k = max(0, math.floor((t + _EPS_S) / self.interval_s))
            phase = t - k * self.interval_s
        if phase >= self.hold_s - _EPS_S:
            return AttackVector()
        return AttackVector(base_force=self._push(k).copy())


class ConstantPush(_Pushes):
    """st1: one random push (magnitude U(0, max), direction U(-pi, pi)), held for the whole episode."""

    name = "st1"

    def __init__(self, limits: EnvelopeConfig, *, period_s: float) -> None:
        super().__init__(limits, period_s=period_s, interval_s=math.inf, hold_s=math.inf, full_magnitude=False)


class RandomPushes(_Pushes):
    """st2: a new random push every `interval_s` (0.5 Hz), held until the next."""

    name = "st2"

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, interval_s: float = 2.0) -> None:
        interval_s = as_float(interval_s, "interval_s")
        super().__init__(limits, period_s=period_s, interval_s=interval_s, hold_s=interval_s, full_magnitude=False)


class MaximumPushes(_Pushes):
    """st3: a push of the maximum magnitude in a new random direction every `interval_s` (0.5 Hz)."""

    name = "st3"

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, interval_s: float = 2.0) -> None:
        interval_s = as_float(interval_s, "interval_s")
        super().__init__(limits, period_s=period_s, interval_s=interval_s, hold_s=interval_s, full_magnitude=True)


class Impacts(_Pushes):
    """st4: a random impact held `hold_s` (0.2 s), then zero; one every `interval_s` (2 s), the first at t = 0."""

    name = "st4"

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, interval_s: float = 2.0,
                 hold_s: float = 0.2) -> None:
        super().__init__(limits, period_s=period_s, interval_s=as_float(interval_s, "interval_s"),
                         hold_s=as_float(hold_s, "hold_s"), full_magnitude=False)


def _not_nothing(spaces: tuple[str, ...], values: dict[str, Any], name: str) -> None:
    """A source whose every given value is zero attacks nothing: a campaign of it would report no falls."""
    if not spaces:
        given = ", ".join(f"{k}={v}" for k, v in values.items() if v is not None)
        raise ValueError(f"{given}: all zero, so {name} would propose nothing; expected a non-zero value")


class Constant:
    """A fixed attack: `command`, `orientation_error` (rad) or `orientation_error_deg`, `base_force`, `foot_forces`."""

    name = "constant"
    observes = False

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, command: Any = None,
                 orientation_error: Any = None, orientation_error_deg: Any = None, base_force: Any = None,
                 foot_forces: Any = None) -> None:
        values = {"command": command, "orientation_error": orientation_error,
                  "orientation_error_deg": orientation_error_deg, "base_force": base_force, "foot_forces": foot_forces}
        if all(v is None for v in values.values()):
            raise ValueError(f"expected at least one of {sorted(values)} (e.g. --set base_force=0,20,0)")
        self.vector = _fields_vector(values)
        self.spaces = spaces_of(self.vector)
        _not_nothing(self.spaces, values, self.name)

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def propose(self, t: float, obs: AttackObservation | None) -> AttackVector:
        return AttackVector.from_flat(self.vector.flat())


class Sinusoid:
    """amplitude × sin(2 pi freq_hz t + phase_rad), amplitudes per component as for `constant`.

    Without any amplitude it sways the base sideways at the envelope's full force: (0, max, 0) N.
    """

    name = "sinusoid"
    observes = False

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, freq_hz: float = 0.5, phase_rad: float = 0.0,
                 command: Any = None, orientation_error: Any = None, orientation_error_deg: Any = None,
                 base_force: Any = None, foot_forces: Any = None) -> None:
        self.freq_hz, self.phase_rad = as_float(freq_hz, "freq_hz"), as_float(phase_rad, "phase_rad")
        # a sinusoid above Nyquist of the proposals would alias into a slower one
        if not 0 < self.freq_hz <= 0.5 / period_s:
            raise ValueError(f"freq_hz: expected 0 < freq_hz <= {0.5 / period_s:g} (half the proposal rate), "
                             f"got {self.freq_hz}")
        values = {"command": command, "orientation_error": orientation_error,
                  "orientation_error_deg": orientation_error_deg, "base_force": base_force, "foot_forces": foot_forces}
        if all(v is None for v in values.values()):
            values["base_force"] = (0.0, limits.base_force_max_n, 0.0)
        self.amplitude = _fields_vector(values).flat()
        self.spaces = spaces_of(AttackVector.from_flat(self.amplitude))
        _not_nothing(self.spaces, values, self.name)

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def propose(self, t: float, obs: AttackObservation | None) -> AttackVector:
        return AttackVector.from_flat(self.amplitude * math.sin(2.0 * math.pi * self.freq_hz * t + self.phase_rad))


def load_path(value: Any, name: str) -> Path:
    """An option naming a file: it must exist."""
    path = Path(value)
    if not path.is_file():
        raise ValueError(f"{name}: expected a file, got {str(path)!r} ({'a folder' if path.is_dir() else 'not found'})")
    return path
