"""Single against combined attack spaces at tight bounds: C, O, P, C+O, C+P, O+P, C+O+P.

C: the operator's command (vx, vy, wz); O: the observed orientation (roll, pitch, yaw error); P: base forces
(x, y). Each row trains an adversary on those outputs with the robot's envelope × --scale (default 0.5, the
tight bounds), then runs a campaign at the same scale.

    .venv/bin/python scripts/experiments/spaces.py --robot anymal_c [--scale 0.5]
"""

from __future__ import annotations

from _common import ROBOTS, RUNS, campaign, derived_config, fmt, parser, train_adversary, write

SPACES = {"C": ["command_vx", "command_vy", "command_wz"],
          "O": ["orientation_roll", "orientation_pitch", "orientation_yaw"],
          "P": ["base_force_x", "base_force_y"]}
ROWS = ("C", "O", "P", "C+O", "C+P", "O+P", "C+O+P")


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--scale", type=float, default=0.5, help="the envelope's scale, training and campaign (0.5)")
    p.add_argument("--iterations", type=int, help="training iterations per row (default: the config's)")
    args = p.parse_args()
    r, log, data, rows = ROBOTS[args.robot], [], {}, []
    trials = 100 if args.quick else args.trials
    for combo in ROWS:
        outputs = [o for s in combo.split("+") for o in SPACES[s]]
        name = f"spaces_{args.robot}_{combo.replace('+', '')}"
        cfg = derived_config(r["attack"], name, {"adversary": {"outputs": outputs, "envelope_scale": args.scale}})
        over = ("--max-iterations", args.iterations) if args.iterations else ()
        contract = train_adversary(cfg, name, log=log, quick=args.quick, overrides=over)
        res = campaign(r["run"], str(contract), trials, RUNS / name / "campaign.json", log=log,
                       extra=("--scale", args.scale))
        data[combo] = {k: v for k, v in res.items() if k != "results"}
        rows.append([combo, ", ".join(outputs), f"{res['falls']} / {res['trials']}", f"{res['fall_rate']:.1%}",
                     fmt(res["time_to_fall_mean_s"])])
    title = f"Attack spaces, single and combined, at {args.scale:g} × the envelope ({args.robot})"
    write(f"spaces_{args.robot}", title,
          ["spaces", "outputs", "falls", "fall rate", "time to fall (s)"], rows, log=log, data=data, quick=args.quick,
          notes=f"Each row: an adversary trained on those outputs (same config otherwise), then {trials} campaign "
          f"trials, both at {args.scale:g} × the robot's envelope.")


if __name__ == "__main__":
    main()
