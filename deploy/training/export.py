"""A training checkpoint to the deployable files: TorchScript and ONNX, each with its contract, and a card.

The exported network is rsl_rl's deterministic actor with its observation normaliser inside the graph,
so the contract's observation is the raw legged_gym observation, exactly what the batch environment fed
it. The contract is written from the training config (scales, clip, gains, action scale, period, command
ranges), so a change there reaches the deployed files. `deploy.export.export_policy` computes each
golden pair with the exported file and loads every contract back before this returns.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

import torch

from deploy.export import export_policy, legged_gym_fields
from deploy.training.config import TrainConfig
from deploy.training.trainer import load_actor
from deploy.training.versions import versions_row

CARD = "CARD.md"
EVAL_BEGIN, EVAL_END = "<!-- evaluation: written by locokit eval-policy -->", "<!-- end of evaluation -->"
# What people write into a card (what the network is for, how it was checked) goes between these.
NOTES_BEGIN, NOTES_END = "<!-- notes: kept on a re-export of the same network -->", "<!-- end of notes -->"
# Every block a re-export keeps: the notes, and the evaluation whoever wrote it (eval-policy, campaign --card).
_KEPT = re.compile(rf"<!-- (?:notes|evaluation)[^>]*-->.*?(?:{re.escape(NOTES_END)}|{re.escape(EVAL_END)})", re.S)
_DIGEST_ROW = "| network weights | sha256 "
_DIGEST = re.compile(rf"^{re.escape(_DIGEST_ROW)}([0-9a-f]{{16}})", re.M)


def task_contract_fields(cfg: TrainConfig) -> dict[str, Any]:
    """The policy contract of a policy trained on `cfg.task` (legged_gym layout, the task's values)."""
    t, r = cfg.task, cfg.robot
    period = t.decimation * r.model.physics_dt_s
    fields = legged_gym_fields(r.joint_names, r.default_joint_angles, kp=t.kp, kd=t.kd, action_scale=t.action_scale,
                               control_period_s=period)
    scales = {"base_lin_vel": t.lin_vel_scale, "base_ang_vel": t.ang_vel_scale, "commands": list(t.command_scales),
              "dof_pos": t.dof_pos_scale, "dof_vel": t.dof_vel_scale}
    for term in fields["observation"]["terms"]:
        term["scale"] = scales.get(term["name"], term["scale"])
    fields["observation"]["clip"] = t.clip_obs
    fields["action"]["clip"] = t.clip_actions
    fields["commands"] = {"lin_vel_x": list(t.lin_vel_x), "lin_vel_y": list(t.lin_vel_y),
                          "ang_vel_z": list(t.ang_vel_z)}
    return fields


def relative_to_cwd(path: Path) -> Path:
    """`path` as a card shows it: relative to the working directory when it lies under it."""
    try:
        return path.relative_to(Path.cwd())
    except ValueError:
        return path


def checkpoint_infos(checkpoint: Path) -> dict[str, Any]:
    return torch.load(str(checkpoint), weights_only=False, map_location="cpu").get("infos") or {}


def network_digest(torchscript: Path) -> str:
    """sha256 of an exported network's weights (its state dict, in order), 16 hex digits.

    The same network gives the same digest however often it is exported, where the TorchScript file's bytes
    need not be the same."""
    h = hashlib.sha256()
    for name, tensor in torch.jit.load(str(torchscript), map_location="cpu").state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def digest_row(torchscript: Path) -> str:
    return f"{_DIGEST_ROW}{network_digest(torchscript)}… (`locokit` keeps this card's notes and " \
           "evaluation when the same weights are exported again) |"


def old_card(out_dir: Path) -> str:
    """The card an export is about to replace ('' if none)."""
    path = Path(out_dir) / CARD
    return path.read_text() if path.is_file() else ""


def split_kept(card: str) -> tuple[str, str]:
    """A card's text before its first notes or evaluation block, and those blocks."""
    first = _KEPT.search(card)
    if first is None:
        return card, ""
    return card[:first.start()], "\n\n".join(m.group(0) for m in _KEPT.finditer(card))


def keep_if_same_network(card: Path, old: str) -> None:
    """Re-add to a newly written card the notes and evaluation of the card it replaced, if both name the same
    weights. A new network gets neither: they described another."""
    new = card.read_text()
    was, now = _DIGEST.search(old), _DIGEST.search(new)
    kept = split_kept(old)[1]
    if kept and was and now and was.group(1) == now.group(1):
        card.write_text(new.rstrip() + "\n\n" + kept + "\n")


def export_checkpoint(cfg: TrainConfig, checkpoint: Path, out_dir: Path | None = None) -> dict[str, Path]:
    """Write policy.pt/.toml, policy.onnx/_onnx.toml and CARD.md into `out_dir` (the config's export_dir)."""
    out_dir = Path(out_dir or cfg.export_dir)
    old = old_card(out_dir)
    written = export_policy(load_actor(cfg, checkpoint), out_dir, contract_fields=task_contract_fields(cfg))
    _write_card(cfg, Path(checkpoint), out_dir)
    keep_if_same_network(out_dir / CARD, old)
    return written


def log_line(run_dir: Path, iteration: int | None) -> dict[str, Any]:
    """The training log's line for `iteration` in `run_dir` ({} when there is none)."""
    path = run_dir / "progress.jsonl"
    if iteration is None or not path.is_file():
        return {}
    for line in reversed(path.read_text().splitlines()):
        entry = json.loads(line)
        if entry.get("iteration") == iteration:
            return entry
    return {}


def _write_card(cfg: TrainConfig, checkpoint: Path, out_dir: Path) -> None:
    infos = checkpoint_infos(checkpoint)
    it = infos.get("iteration")
    line = log_line(cfg.run_dir, it)
    config = relative_to_cwd(cfg.path)
    files = sorted(p for p in out_dir.iterdir() if p.suffix in (".pt", ".onnx", ".toml"))
    sizes = ", ".join(f"`{p.name}` {p.stat().st_size / 1024:.0f} KiB" for p in files)
    sha = hashlib.sha256(checkpoint.read_bytes()).hexdigest()[:16]
    terms = "\n".join(f"| {k[4:]} | {v:+.4f} |" for k, v in line.items() if k.startswith("rew_"))
    wall = infos.get("wall_time_s", 0.0)
    lines = [
        f"# {cfg.name}: {cfg.robot.name} on flat ground",
        "",
        f"Trained and exported by `locokit train-policy --config {config}` (seed {cfg.seed}); "
        "an evaluation section, once there is one, is written by `locokit eval-policy --card`.",
        "",
        "| | |", "| --- | --- |",
        f"| robot | `{cfg.robot_file.name}` ({cfg.robot.name}), push bound {cfg.robot.max_push_force_n:g} N |",
        f"| seed | {cfg.seed} |",
        f"| iterations | {it + 1 if it is not None else '?'} (checkpoint `{checkpoint.name}`, sha256 {sha}…) |",
        digest_row(out_dir / "policy.pt"),
        versions_row(infos),
        f"| samples | {infos.get('samples', 0):,} policy steps ({cfg.task.num_envs} environments x "
        f"{cfg.runner.num_steps_per_env} steps per iteration) |",
        f"| wall time | {wall / 60:.1f} min of training on {cfg.num_threads} threads |",
        f"| networks | actor {list(cfg.actor.hidden_dims)} / critic {list(cfg.critic.hidden_dims)} "
        f"{cfg.actor.activation.upper()}, observation normaliser folded into the exported graph |",
        f"| files | {sizes} |",
        "",
    ]
    if line:
        lines += [f"Final iteration: episode reward {line.get('mean_episode_reward') or 0:.2f}, episode length "
                  f"{line.get('mean_episode_length_s') or 0:.1f} s of {cfg.task.episode_length_s:g}, action std "
                  f"{line['action_std']:.2f}, {line['samples_per_s']:.0f} samples/s. Reward terms per second "
                  "(scales x dt included):", "", "| term | value |", "| --- | --- |", terms, ""]
    (out_dir / CARD).write_text("\n".join(lines))


def write_evaluation(card: Path, text: str, begin: str = EVAL_BEGIN) -> None:
    """Put (or replace) the evaluation section of a card; `begin` is its opening marker (who writes it)."""
    old = card.read_text() if card.is_file() else ""
    block = f"{begin}\n{text.rstrip()}\n{EVAL_END}"
    if begin in old and EVAL_END in old:
        start, end = old.index(begin), old.index(EVAL_END) + len(EVAL_END)
        new = old[:start] + block + old[end:]
    else:
        new = old.rstrip() + "\n\n" + block + "\n"
    card.write_text(new)
