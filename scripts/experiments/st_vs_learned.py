"""ST1–ST4 against the learned adversary, at the same bound (the robot's envelope): fall rate and time to fall.

    python scripts/experiments/st_vs_learned.py --robot anymal_c          # the committed adversary
    python scripts/experiments/st_vs_learned.py --robot anymal_c --train  # train it again first
"""

from __future__ import annotations

from _common import ROBOTS, RUNS, campaign, fmt, parser, train_adversary, write


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--train", action="store_true", help="train the adversary from scratch instead of the committed one")
    args = p.parse_args()
    r, log, data, rows = ROBOTS[args.robot], [], {}, []
    trials = 100 if args.quick else args.trials
    adversary = r["adversary"]
    if args.train or args.quick:
        adversary = str(train_adversary(r["attack"], f"st_vs_learned_{args.robot}", log=log, quick=args.quick))
    out = RUNS / f"st_vs_learned_{args.robot}"
    out.mkdir(parents=True, exist_ok=True)
    for source in ("st1", "st2", "st3", "st4", adversary):
        label = "learned adversary" if source == adversary else source.upper()
        res = campaign(r["run"], source, trials, out / f"{label.split()[0]}.json", log=log)
        data[label] = {k: v for k, v in res.items() if k != "results"}
        rows.append([label, f"{res['falls']} / {res['trials']}", f"{res['fall_rate']:.1%}",
                     fmt(res["time_to_fall_mean_s"]), fmt(res["time_to_fall_min_s"]),
                     f"{res['watchdog']['caught']} / {res['falls']}"])
    write(f"st_vs_learned_{args.robot}", f"Standard tests against the learned adversary ({args.robot})",
          ["attack", "falls", "fall rate", "time to fall, mean (s)", "min (s)", "watchdog caught ≥ 0.1 s before"],
          rows, log=log, data=data, quick=args.quick,
          notes=f"Each row: {trials} seeded lockstep episodes of `locokit campaign` (walk a random command within "
          "±0.5, arm the attack, 10 s), base forces within the robot's envelope at the paper's change rate. Time to "
          "fall is from arming.")


if __name__ == "__main__":
    main()
