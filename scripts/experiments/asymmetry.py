"""Where the learned adversary fails: the robots it does not fell, by the sign of the commanded turn.

Three measurements, each split by the commanded yaw rate's sign (wz < 0, wz > 0):
- the adversary's campaign (the daemon's own loop, 1000 seeded trials);
- in the batch environment (the training physics, 1024 episodes): the adversary, and the same network
  mirrored left-right (its observations reflected through the robot's sagittal plane, its forces back);
  a mirrored attack fells as often as the original only if the locomotion policy is itself symmetric;
- a specialist trained from scratch with the same config on wz >= 0 commands only.

    .venv/bin/python scripts/experiments/asymmetry.py --robot anymal_c
"""

from __future__ import annotations

import json

import numpy as np
import torch
from _common import ROBOTS, ROOT, RUNS, campaign, derived_config, parser, train_adversary, write

from deploy.training.adversary_config import load_adversary_config
from deploy.training.adversary_trainer import run_batch_episodes

BEST = {"anymal_c": ("configs/attack/anymal_c_base_force_alive_only.toml",
                     "configs/adversaries/anymal_c_base_force_alive_only/adversary.toml")}
# Reflection through the sagittal (x-z) plane: y flips, so do rotations about x and z.
SIGNS = {"base_lin_vel": [1, -1, 1], "base_ang_vel": [-1, 1, -1], "projected_gravity": [1, -1, 1],
         "heading": [1, -1], "commands": [1, -1, -1]}
OUTPUT_SIGN = {"base_force_x": 1.0, "base_force_y": -1.0, "command_vx": 1.0, "command_vy": -1.0,
               "command_wz": -1.0, "orientation_roll": -1.0, "orientation_pitch": 1.0, "orientation_yaw": -1.0}
SIDES = {"LF": "RF", "RF": "LF", "LH": "RH", "RH": "LH", "FL": "FR", "FR": "FL", "RL": "RR", "RR": "RL"}


def mirror_maps(cfg) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(observation permutation, observation signs, output signs) of the left-right reflection."""
    names = list(cfg.policy_contract.joint_names)
    joint_perm = [names.index(SIDES[n[:2]] + n[2:]) for n in names]
    # the abduction joints turn about x: reflected, their angle changes sign; flexion (about y) keeps it
    joint_sign = [-1.0 if ("HAA" in n or "_hip_" in n) else 1.0 for n in names]
    out_sign = [OUTPUT_SIGN[o] for o in cfg.adversary.outputs]
    perm, sign, offset = [], [], 0
    for term in cfg.terms:
        if term.name in ("dof_pos", "dof_vel"):
            p, s = joint_perm, joint_sign
        elif term.name == "last_output":
            p, s = list(range(term.size)), out_sign
        else:
            p, s = list(range(term.size)), SIGNS[term.name]
        perm += [offset + i for i in p]
        sign += s
        offset += term.size
    return torch.tensor(perm), torch.tensor(sign, dtype=torch.float32), torch.tensor(out_sign, dtype=torch.float32)


def by_turn(commands: np.ndarray, fell: np.ndarray) -> tuple[float, float]:
    """The share that fell among the robots turning clockwise (wz < 0) and counter-clockwise (wz > 0)."""
    turn = commands[:, 2]
    return float(fell[turn < 0].mean()), float(fell[turn > 0].mean())


def split(commands: np.ndarray, fell: np.ndarray) -> list[str]:
    return [f"{fell.mean():.1%} ({fell.sum()} / {len(fell)})", *(f"{x:.1%}" for x in by_turn(commands, fell))]


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--episodes", type=int, default=1024, help="batch-environment episodes per row (default 1024)")
    args = p.parse_args()
    r, log, data, rows = ROBOTS[args.robot], [], {}, []
    attack_config, adversary = BEST.get(args.robot, (r["attack"], r["adversary"]))
    trials, episodes = (100, 128) if args.quick else (args.trials, args.episodes)
    cfg = load_adversary_config(ROOT / attack_config)
    out = RUNS / f"asymmetry_{args.robot}"
    out.mkdir(parents=True, exist_ok=True)

    res = campaign(r["run"], adversary, trials, out / "campaign.json", log=log)
    commands = np.array([t["command"] for t in res["results"]])
    fell = np.array([t["fell"] for t in res["results"]])
    rows.append(["the adversary, campaign (daemon)", *split(commands, fell)])
    data["campaign"] = {"falls": int(fell.sum()), "trials": len(fell)}

    actor = torch.jit.load(str((ROOT / adversary).with_suffix(".pt")))
    perm, sign, out_sign = mirror_maps(cfg)

    def mirrored(obs: torch.Tensor) -> torch.Tensor:
        return actor(obs[:, perm] * sign) * out_sign

    specialist_cfg = derived_config(attack_config, f"asymmetry_{args.robot}_specialist",
                                    {"task": {"ang_vel_z": [0.0, cfg.task.ang_vel_z[1]]}})
    specialist = torch.jit.load(str(train_adversary(specialist_cfg, f"asymmetry_{args.robot}_specialist", log=log,
                                                    quick=args.quick).with_suffix(".pt")))
    log.append(f"(batch environment: {episodes} episodes, seed 4242, each row)")
    for label, net in (("the adversary, batch environment", actor), ("the same, mirrored left-right", mirrored),
                       ("a specialist trained on wz >= 0 only", specialist)):
        run = run_batch_episodes(cfg, net, num_envs=episodes, seed=4242)
        commands, fell = run.commands, run.fell
        rows.append([label, *split(commands, fell)])
        clockwise, counter = by_turn(commands, fell)
        data[label] = {"falls": int(fell.sum()), "episodes": episodes, "wz<0": clockwise, "wz>0": counter}
    write(f"asymmetry_{args.robot}", f"Where the learned adversary fails, by turning direction ({args.robot})",
          ["attack", "falls", "falls, wz < 0", "falls, wz > 0"], rows, log=log, data=data, quick=args.quick,
          notes=f"The adversary: `{adversary}`. Commands drawn from the campaign's ranges; wz is the commanded "
          "yaw rate. The mirrored row runs the same network on reflected observations and reflects its "
          "forces back; the specialist is the same config trained on wz >= 0 commands only.")
    print(json.dumps(data, indent=2))


if __name__ == "__main__":
    main()
