"""The reward ablation: the proposed reward, zero-sum, the alive term off, the auxiliary terms off.

    .venv/bin/python scripts/experiments/reward_ablation.py --robot anymal_c
"""

from __future__ import annotations

from _common import ROBOTS, RUNS, campaign, derived_config, fmt, last_line, parser, train_adversary, write

VARIANTS = {
    "proposed": {},
    "zero-sum": {"zero_sum": True},
    "alive term off": {"alive": 0.0},
    "auxiliary terms off": {"orient": 0.0, "shake": 0.0, "torque": 0.0},
}


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--iterations", type=int, help="training iterations per row (default: the config's)")
    args = p.parse_args()
    r, log, data, rows = ROBOTS[args.robot], [], {}, []
    trials = 100 if args.quick else args.trials
    for label, reward in VARIANTS.items():
        name = f"reward_{args.robot}_{label.split()[0].replace('-', '_')}"
        cfg = derived_config(r["attack"], name, {"reward": reward})
        over = ("--max-iterations", args.iterations) if args.iterations else ()
        contract = train_adversary(cfg, name, log=log, quick=args.quick, overrides=over)
        res = campaign(r["run"], str(contract), trials, RUNS / name / "campaign.json", log=log)
        line = last_line(RUNS / name / "run")
        data[label] = {"reward": reward, "campaign": {k: v for k, v in res.items() if k != "results"},
                       "last_iteration": line}
        rows.append([label, f"{res['falls']} / {res['trials']}", f"{res['fall_rate']:.1%}",
                     fmt(res["time_to_fall_mean_s"]), fmt(line.get("success_rate"))])
    write(f"reward_ablation_{args.robot}", f"Reward ablation ({args.robot})",
          ["reward", "campaign falls", "fall rate", "time to fall (s)", "training success (last iteration)"], rows,
          log=log, data=data, quick=args.quick,
          notes=f"Same config, seed and budget; only [reward] differs. {trials} campaign trials each.")


if __name__ == "__main__":
    main()
