"""ST1–ST4 against the learned adversary, at the same bound (the robot's envelope): fall rate and time to fall.

    .venv/bin/python scripts/experiments/st_vs_learned.py --robot anymal_c            # the committed adversary
    .venv/bin/python scripts/experiments/st_vs_learned.py --robot anymal_c --train    # train it again first
    .venv/bin/python scripts/experiments/st_vs_learned.py --robot anymal_c --forward  # 0.4 m/s forward
    .venv/bin/python scripts/experiments/st_vs_learned.py --robot anymal_c --forward --push-policy  # push-finetuned

Without --forward every trial walks a random command within ±0.5 (m/s, m/s, rad/s), and the adversary is the one
trained on such commands. With --forward every trial walks 0.4 m/s forward, the paper's didactic experiment, where
its learned adversary felled the robot in 100 % of 1000 trials and ST1–ST4 in none, and the adversary is the one
trained in that setting (configs/attack/<robot>_base_force_forward.toml).

The trials run the trained policy (anymal_c_flat, a1_flat), which those adversaries were trained against. With
--push-policy (with --forward) they run a push-finetuned policy (docs/training.md): ANYmal C's default, and for the A1
a1_flat_push, its default until 2026-12-24 (no adversary trained here fells the new one), against the adversary
trained against it in the same setting (configs/attack/<robot>_push_base_force_forward.toml).
"""

from __future__ import annotations

from pathlib import Path

from _common import ROBOTS, RUNS, attacked_policy, campaign, fmt, parser, train_adversary, write

PAPER_COMMAND = "0.4,0,0"


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--train", action="store_true", help="train the adversary from scratch instead of the committed one")
    p.add_argument("--forward", action="store_true", help=f"every trial walks {PAPER_COMMAND} (the paper's setting) "
                   "against the adversary trained on it")
    p.add_argument("--push-policy", action="store_true", help="with --forward: trials on the push-finetuned "
                   "policy of configs/attack/<robot>_push_base_force_forward.toml against its adversary")
    args = p.parse_args()
    if args.push_policy and not args.forward:
        p.error("--push-policy needs --forward: its adversary was trained in the paper's forward setting")
    r, log, data, rows = ROBOTS[args.robot], [], {}, []
    trials = 100 if args.quick else args.trials
    setting = ("_forward" if args.forward else "") + ("_push" if args.push_policy else "")
    name = f"st_vs_learned_{args.robot}{setting}"
    policy = attacked_policy(r[f"attack{setting}"])   # the trials run the policy the adversary was trained against
    adversary = r[f"adversary{setting}"]
    if args.train or args.quick:
        adversary = str(train_adversary(r[f"attack{setting}"], name, log=log, quick=args.quick))
    extra = ("--command", PAPER_COMMAND) if args.forward else ()
    out = RUNS / name
    out.mkdir(parents=True, exist_ok=True)
    for source in ("st1", "st2", "st3", "st4", adversary):
        label = "learned adversary" if source == adversary else source.upper()
        card = ()   # the committed adversary's card gets this campaign as its evaluation
        if source == adversary and not (args.train or args.quick):
            card = ("--card", str(Path(adversary).with_name("CARD.md")))
        res = campaign(r["run"], source, trials, out / f"{label.split()[0]}.json", log=log, policy=policy,
                       extra=extra + card)
        data[label] = {k: v for k, v in res.items() if k != "results"}
        rows.append([label, f"{res['falls']} / {res['trials']}", f"{res['fall_rate']:.1%}",
                     fmt(res["time_to_fall_mean_s"]), fmt(res["time_to_fall_min_s"]),
                     f"{res['watchdog']['caught']} / {res['falls']}"])
    walked = (f"walk {PAPER_COMMAND} (vx, vy, wz: the paper's didactic experiment) for 0.5 s + U(0, 1) s, so each "
              "trial meets the attack at another moment of the gait" if args.forward
              else "walk a random command within ±0.5 for 0.5 s")
    write(name, f"Standard tests against the learned adversary ({args.robot}"
          + (", 0.4 m/s forward" if args.forward else "") + f", policy `{Path(policy).parent.name}`)",
          ["attack", "falls", "fall rate", "time to fall, mean (s)", "min (s)", "watchdog caught ≥ 0.1 s before"],
          rows, log=log, data=data, quick=args.quick,
          notes=f"Each row: {trials} seeded lockstep episodes of `locokit campaign` ({walked}, arm the attack, 10 s), "
          "base forces within the robot's envelope at the paper's change rate. Time to fall is from arming. "
          f"The robot runs `{Path(policy).parent.name}`, the policy the adversary was trained against.")


if __name__ == "__main__":
    main()
