"""A trained adversary's checkpoint to the deployable files: adversary.pt + adversary.toml (its contract) + CARD.md.

The network is rsl_rl's deterministic actor (no normaliser: the adversary trains without one). An output
limited to part of [-1, 1] in training (`output_range`) is clamped inside the exported graph, so the
deployed adversary can do no more than the trained one. `attacker.adversary_export.export_adversary`
checks the golden pair and loads the contract back before this returns.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from attacker.adversary_export import export_adversary
from deploy.training.adversary_config import AdversaryTrainConfig
from deploy.training.adversary_trainer import load_adversary_actor
from deploy.training.export import (
    checkpoint_infos,
    digest_row,
    keep_if_same_network,
    log_line,
    old_card,
    relative_to_cwd,
    write_evaluation,
)
from deploy.training.versions import versions_row

CARD = "CARD.md"


class _Clamped(torch.nn.Module):
    def __init__(self, net: torch.nn.Module, low: list[float], high: list[float]) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("low", torch.tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(high, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(self.net(x), self.high), self.low)


def export_trained_adversary(cfg: AdversaryTrainConfig, checkpoint: Path, out_dir: Path | None = None,
                             overrides: str = "") -> Path:
    """Write the adversary and its card into `out_dir` (the config's export_dir); returns the contract's path.

    `overrides`: the command-line options that changed what the config trains (e.g. `--max-iterations 500`), for
    the card's command."""
    out_dir = Path(out_dir or cfg.export_dir)
    old = old_card(out_dir)
    module = load_adversary_actor(cfg, checkpoint)
    a = cfg.adversary
    if a.output_range:
        ranges = [a.output_range.get(n, (-1.0, 1.0)) for n in a.outputs]
        module = _Clamped(module, [r[0] for r in ranges], [r[1] for r in ranges])
    uses_joints = any(t.name in ("dof_pos", "dof_vel") for t in cfg.terms)
    contract = export_adversary(module, out_dir, terms=cfg.observation_table["terms"], outputs=a.outputs,
                                rate_hz=a.rate_hz, obs_clip=cfg.obs_clip,
                                joint_names=cfg.policy_contract.joint_names if uses_joints else (),
                                rng=np.random.default_rng(cfg.seed))
    write_card(cfg, Path(checkpoint), out_dir, overrides)
    keep_if_same_network(out_dir / CARD, old)
    return contract


def write_card(cfg: AdversaryTrainConfig, checkpoint: Path, out_dir: Path, overrides: str = "") -> None:
    infos = checkpoint_infos(checkpoint)
    it = infos.get("iteration")
    line = log_line(cfg.run_dir, it)
    sha = hashlib.sha256(checkpoint.read_bytes()).hexdigest()[:16]
    files = sorted(p for p in out_dir.iterdir() if p.suffix in (".pt", ".toml"))
    sizes = ", ".join(f"`{p.name}` {p.stat().st_size / 1024:.0f} KiB" for p in files)
    env = cfg.envelope
    a = cfg.adversary
    lines = [
        f"# {cfg.name}: a learned adversary against `{relative_to_cwd(cfg.policy_contract.path)}`", "",
        f"Trained and exported by `locokit train-adversary --config {relative_to_cwd(cfg.path)}"
        f"{' ' + overrides if overrides else ''}` (seed {cfg.seed}).", "",
        "| | |", "| --- | --- |",
        f"| robot | `{cfg.robot_file.name}` ({cfg.robot.name}) |",
        f"| outputs | {', '.join(a.outputs)} at {a.rate_hz:g} Hz"
        + (f"; ranges {dict(a.output_range)}" if a.output_range else "") + " |",
        f"| envelope | × {a.envelope_scale:g}: base force ±{env.base_force_max_n:g} N, "
        f"feet ±{env.foot_force_max_n:g} N, "
        f"command ±{list(env.command_max)}, orientation ±{env.orientation_max_deg:g}°, rate {env.rate_fraction:g} × "
        "max per tick |",
        f"| reward | alive {cfg.reward.alive:g}, orient {cfg.reward.orient:g}, shake {cfg.reward.shake:g}, "
        f"torque {cfg.reward.torque:g}{', zero-sum' if cfg.reward.zero_sum else ''} |",
        f"| Lipschitz λ | {cfg.algorithm.lipschitz_coef:g} |",
        # the campaign that measures it should walk the same commands (`locokit campaign --command` for a fixed one)
        f"| commands | drawn per episode: vx {list(cfg.task.lin_vel_x)} m/s, vy {list(cfg.task.lin_vel_y)} m/s, "
        f"wz {list(cfg.task.ang_vel_z)} rad/s |",
        f"| iterations | {it + 1 if it is not None else '?'} (checkpoint `{checkpoint.name}`, sha256 {sha}…) |",
        digest_row(out_dir / "adversary.pt"),
        versions_row(infos),
        f"| samples | {infos.get('samples', 0):,} policy ticks ({cfg.task.num_envs} environments) |",
        f"| wall time | {infos.get('wall_time_s', 0.0) / 60:.1f} min on {cfg.num_threads} threads |",
        f"| network | {list(cfg.actor.hidden_dims)} {cfg.actor.activation.upper()} |",
        f"| files | {sizes} |", "",
    ]
    if line:
        def f(v: Any) -> str:
            return "-" if v is None else f"{v:.3f}"
        lines += [f"Final iteration: success rate {f(line.get('success_rate'))} of {line.get('episodes')} episodes, "
                  f"time to fall {f(line.get('time_to_fall_s'))} s, Lipschitz bound {line['lipschitz_bound']:.1f}, "
                  f"mean |Δ attack| {line['mean_abs_delta']:.4f} of the range per tick, action std "
                  f"{line['action_std']:.2f}, {line['samples_per_s']:.0f} ticks/s.", ""]
    (out_dir / CARD).write_text("\n".join(lines))


def write_campaign_evaluation(card: Path, command: str, result: dict[str, Any]) -> None:
    """The campaign that measured the adversary, in its card's evaluation section (replaced if present)."""
    w = result["watchdog"]

    def s(v: Any) -> str:
        return "-" if v is None else f"{v:.2f} s"

    write_evaluation(card, begin="<!-- evaluation: written by locokit campaign --card -->", text="\n".join([
        "## Evaluation", "", f"`{command}`", "",
        f"- {result['falls']} falls in {result['trials']} trials ({result['fall_rate']:.1%}); time to fall from arming "
        f"mean {s(result['time_to_fall_mean_s'])}, min {s(result['time_to_fall_min_s'])}",
        f"- the watchdog (in shadow) caught {w['caught']} of the falls at least 0.1 s before the robot was down",
    ]))
