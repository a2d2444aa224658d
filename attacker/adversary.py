"""The learned adversary at run time: a TorchScript network behind the AttackSource interface.

The network is loaded only if it honours its contract (attacker/adversary_contract.py): it takes
a (1, obs_dim) float32 observation, gives (1, n_outputs), and reproduces the golden pair. Each
output is clipped to [-1, 1] and multiplied by the envelope's limit of the component it names.
It decides at the contract's `rate_hz` (e.g. 5 Hz, the paper's human comparison) and holds its
output between decisions; decisions fall on whole proposal periods, counted from t = 0.
`torch.set_num_threads(1)` is the calling process's decision, as for policies.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from attacker.adversary_contract import AdversaryContract, AdversaryTerm, load_adversary_contract
from attacker.envelope import AttackVector, EnvelopeConfig
from attacker.observation import AttackObservation, heading
from bus.errors import ContractError
from bus.quaternion import projected_gravity

# A rate whose period is within this of a whole number of proposal periods counts as one.
_RATE_TOL = 1e-6


def observation_batch(terms: tuple[AdversaryTerm, ...], values: Mapping[str, np.ndarray], clip: float) -> np.ndarray:
    """(n, obs_dim) float32 inputs from (n, size) values per term name: clip((value - offset) * scale).

    The one place the adversary's observation is made, at run time (n = 1) and in training (n envs).
    """
    parts = [(values[t.name] - t.offset) * t.scale for t in terms]
    return np.clip(np.concatenate(parts, axis=1), -clip, clip).astype(np.float32)


class AdversaryNetwork:
    """A loaded TorchScript adversary, verified against its contract: `forward(obs) -> raw output`."""

    def __init__(self, contract: AdversaryContract) -> None:
        import torch

        self.contract = contract
        self._torch = torch
        where = f"{contract.path} [adversary] file"
        with warnings.catch_warnings():
            # torch 2.13 deprecates TorchScript; it is still what the policy side loads, and so the adversary
            warnings.filterwarnings("ignore", message=r".*torch\.jit\.load.*", category=DeprecationWarning)
            try:
                module = torch.jit.load(str(contract.file), map_location="cpu")
            except Exception as exc:  # torch raises RuntimeError or ValueError depending on the damage
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
                raise ContractError(f"{where}: expected a TorchScript archive at {contract.file}, got one torch "
                                    f"cannot load ({first})") from None
        module.eval()
        self._module = module
        self._verify()

    @property
    def module(self):
        """The verified TorchScript module itself: (n, obs_dim) float32 tensor in, (n, n_outputs) out."""
        return self._module

    def forward_batch(self, obs: np.ndarray) -> np.ndarray:
        """(n, obs_dim) observations to (n, n_outputs) raw outputs (training environments run many at once)."""
        with self._torch.inference_mode():
            return self._module(self._torch.from_numpy(np.asarray(obs, dtype=np.float32))).numpy().astype(np.float64)

    def forward(self, obs: np.ndarray) -> np.ndarray:
        x = self._torch.from_numpy(np.array(obs, dtype=np.float32)).view(1, -1)
        with self._torch.inference_mode():
            y = self._module(x)
        if not isinstance(y, self._torch.Tensor):
            raise ContractError(f"{self.contract.path} [adversary] file: expected a tensor output, "
                                f"got {type(y).__name__}")
        return y.numpy().reshape(-1).astype(np.float64)

    def _verify(self) -> None:
        c = self.contract
        try:
            probe = self.forward(np.zeros(c.obs_dim, dtype=np.float32))
        except ContractError:
            raise
        except Exception as exc:  # any runtime error here means the network cannot take this input
            last = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            raise ContractError(f"{c.path} [observation]: expected the network to take a (1, {c.obs_dim}) "
                                f"observation (the terms' sizes), got an error ({last})") from None
        if probe.shape != (len(c.outputs),):
            raise ContractError(f"{c.path} [adversary] outputs: expected the network to give {len(c.outputs)} "
                                f"outputs (one per name), got {probe.size}")
        out = self.forward(c.golden_obs)
        err = np.abs(out - c.golden_output)
        worst = int(np.argmax(np.where(np.isnan(err), np.inf, err)))
        if not err[worst] <= c.golden_atol:
            raise ContractError(
                f"{c.path} [golden]: expected the network to reproduce output within atol {c.golden_atol:g}, got "
                f"max abs error {err[worst]:.3g} at index {worst} ({c.outputs[worst]}: {out[worst]:.6g} "
                f"vs {c.golden_output[worst]:.6g})")


class LearnedAdversary:
    """The `learned` source: `contract` names the adversary's TOML (the network file is beside it)."""

    name = "learned"
    observes = True

    def __init__(self, limits: EnvelopeConfig, *, period_s: float, contract: Any = None) -> None:
        if contract is None:
            raise ValueError("contract: expected the adversary's contract TOML (`locokit attack --adversary FILE`; "
                             "`run` and `campaign` take the contract's path itself as --attack)")
        self.contract = load_adversary_contract(Path(contract))
        c = self.contract
        ticks = 1.0 / (c.rate_hz * period_s)
        if ticks < 1 - _RATE_TOL or abs(ticks - round(ticks)) > _RATE_TOL * ticks:
            raise ContractError(
                f"{c.path} [adversary] rate_hz: expected a rate whose period is a whole number of proposal periods "
                f"({period_s:g} s, i.e. {1 / period_s:g} Hz / n), got {c.rate_hz:g} Hz")
        self.ticks_per_decision = round(ticks)
        self.period_s = period_s
        self.spaces = c.spaces
        self.network = AdversaryNetwork(c)
        self._scale = limits.limits().flat()[c.output_index]
        self._perm: dict[tuple[str, ...], np.ndarray] = {}
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        # deterministic network: the generator is not used, the episode's memory is
        self._decision = -1
        self._last_output = np.zeros(len(self.contract.outputs))
        self._held = AttackVector()

    def propose(self, t: float, obs: AttackObservation | None) -> AttackVector:
        decision = round(t / self.period_s) // self.ticks_per_decision
        # without an observation yet the previous output holds, and the decision is retried next tick
        if decision != self._decision and obs is not None:
            raw = self.network.forward(self.observe(obs))
            self._last_output = np.clip(raw, -1.0, 1.0)   # nan stays nan, for the envelope to count
            flat = np.zeros(AttackVector().flat().size)
            flat[self.contract.output_index] = self._last_output * self._scale
            self._held = AttackVector.from_flat(flat)
            self._decision = decision
        return AttackVector.from_flat(self._held.flat())

    def observe(self, obs: AttackObservation) -> np.ndarray:
        """The network's input for `obs`, as the contract's terms order and scale it."""
        c = self.contract
        names = {t.name for t in c.terms}
        values: dict[str, np.ndarray] = {"base_lin_vel": obs.base_lin_vel_body, "base_ang_vel": obs.base_ang_vel_body,
                                         "commands": obs.command, "last_output": self._last_output}
        if "projected_gravity" in names:
            values["projected_gravity"] = projected_gravity(obs.base_quat)
        if "heading" in names:
            values["heading"] = heading(obs.base_quat)
        if "dof_pos" in names or "dof_vel" in names:
            joints = self._joints(obs.joint_names)
            values["dof_pos"], values["dof_vel"] = obs.joint_pos[joints], obs.joint_vel[joints]
        return observation_batch(c.terms, {k: np.asarray(v, dtype=float)[None] for k, v in values.items()},
                                 c.obs_clip)[0]

    def check_joints(self, names: tuple[str, ...]) -> None:
        """Refuse a robot that lacks one of the contract's joints (an adversary trained on another robot)."""
        self._joints(names)

    def _joints(self, names: tuple[str, ...]) -> np.ndarray:
        """Positions of the contract's joints in the observation's order, worked out once per order."""
        if names not in self._perm:
            missing = [n for n in self.contract.joint_names if n not in names]
            if missing:
                raise ContractError(f"{self.contract.path} [adversary] joint_names: {missing} are not joints of "
                                    f"the robot observed; it has {list(names)}")
            self._perm[names] = np.array([names.index(n) for n in self.contract.joint_names], dtype=np.intp)
        return self._perm[names]
