"""Export a torch adversary to TorchScript with its contract; and a random-weights one for tests.

The golden pair is computed by running the written file itself, and the contract is loaded
back (network included) before `export_adversary` returns, so a file it wrote always loads.
Trained adversaries (issue 8) go through the same function.

    python -m attacker.adversary_export OUT_DIR      # a random-weights adversary: adversary.pt + adversary.toml
"""

from __future__ import annotations

import argparse
import itertools
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
import torch

from attacker.adversary import AdversaryNetwork
from attacker.adversary_contract import PER_JOINT, PER_OUTPUT, TERM_SIZES, load_adversary_contract
from bus.files import replacing_files

# The paper's human-comparison adversary: no joint states, base forces and the twist, at 5 Hz.
DEFAULT_TERMS: tuple[dict[str, Any], ...] = (
    {"name": "base_lin_vel", "scale": 2.0}, {"name": "base_ang_vel", "scale": 0.25},
    {"name": "projected_gravity", "scale": 1.0}, {"name": "commands", "scale": [2.0, 2.0, 0.25]},
    {"name": "last_output", "scale": 1.0},
)
DEFAULT_OUTPUTS = ("base_force_x", "base_force_y", "command_vx", "command_vy", "command_wz")


def _obs_dim(terms: Sequence[Mapping[str, Any]], n_joints: int, n_outputs: int) -> int:
    sizes = {PER_JOINT: n_joints, PER_OUTPUT: n_outputs}
    return sum(sizes.get(TERM_SIZES[t["name"]], TERM_SIZES[t["name"]]) for t in terms)


def _plain(term: Mapping[str, Any]) -> dict[str, Any]:
    # tomli_w writes only builtins; a caller may hand over numpy scales or offsets
    plain = (np.ndarray, np.generic, tuple)
    return {k: (np.asarray(v).tolist() if isinstance(v, plain) else v) for k, v in term.items()}


def export_adversary(module: torch.nn.Module, out_dir: Path | str, *, terms: Sequence[Mapping[str, Any]],
                     outputs: Sequence[str], rate_hz: float, joint_names: Sequence[str] = (), obs_clip: float = 100.0,
                     rng: np.random.Generator, name: str = "adversary") -> Path:
    """Write `<name>.pt` and `<name>.toml` into `out_dir`; returns the contract's path."""
    out_dir = Path(out_dir)
    obs_dim = _obs_dim(terms, len(joint_names), len(outputs))
    module = module.eval()
    golden_obs = rng.uniform(-1.0, 1.0, obs_dim).astype(np.float32)
    with replacing_files(out_dir, name) as staging:   # a refused export leaves the one it would replace
        net_path, contract_path = staging / f"{name}.pt", staging / f"{name}.toml"
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning)   # torch 2.13 deprecates TorchScript
            torch.jit.script(module).save(str(net_path))
            written = torch.jit.load(str(net_path))
        # the golden output is what the written file computes, so the pair also checks that export kept the network
        with torch.inference_mode():
            golden_out = written(torch.from_numpy(golden_obs).view(1, -1)).reshape(-1)
        adversary: dict[str, Any] = {"file": net_path.name, "rate_hz": float(rate_hz), "outputs": list(outputs)}
        if joint_names:
            adversary["joint_names"] = list(joint_names)
        fields = {
            "adversary": adversary,
            "observation": {"clip": float(obs_clip), "terms": [_plain(t) for t in terms]},
            "golden": {"obs": [float(v) for v in golden_obs], "output": [float(v) for v in golden_out], "atol": 1e-5},
        }
        contract_path.write_text(tomli_w.dumps(fields))
        AdversaryNetwork(load_adversary_contract(contract_path))
    return out_dir / contract_path.name


class _Mlp(torch.nn.Module):
    def __init__(self, sizes: Sequence[int]) -> None:
        super().__init__()
        layers: list[torch.nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(sizes)):
            layers.append(torch.nn.Linear(a, b))
            layers.append(torch.nn.ELU() if i < len(sizes) - 2 else torch.nn.Tanh())
        self.net = torch.nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def export_random_adversary(out_dir: Path | str, *, rng: np.random.Generator,
                            terms: Sequence[Mapping[str, Any]] = DEFAULT_TERMS,
                            outputs: Sequence[str] = DEFAULT_OUTPUTS, rate_hz: float = 5.0,
                            joint_names: Sequence[str] = (), hidden: Sequence[int] = (32, 32),
                            name: str = "adversary") -> Path:
    """An untrained adversary (weights from `rng`, tanh outputs) with a valid contract: for tests and demos."""
    obs_dim = _obs_dim(terms, len(joint_names), len(outputs))
    module = _Mlp([obs_dim, *hidden, len(outputs)])
    with torch.no_grad():   # weights from the generator given, not torch's global one
        for p in module.parameters():
            p.copy_(torch.from_numpy(rng.normal(0.0, 1.0 / np.sqrt(p.shape[-1]), tuple(p.shape)).astype(np.float32)))
    return export_adversary(module, out_dir, terms=terms, outputs=outputs, rate_hz=rate_hz,
                            joint_names=joint_names, rng=rng, name=name)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Export a random-weights adversary with a valid contract.")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rate-hz", type=float, default=5.0)
    args = parser.parse_args()
    print(export_random_adversary(args.out_dir, rng=np.random.default_rng(args.seed), rate_hz=args.rate_hz))
