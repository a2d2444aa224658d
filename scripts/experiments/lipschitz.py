"""λ = 0 against λ > 0: the Lipschitz penalty makes the attack smoother at a comparable success rate.

Two adversaries from the same config and seed, differing only in λ; each measured in the batch environment
(share that fell, mean |Δ attack| per tick, share of spectral energy above 5 Hz) and by a campaign.

    .venv/bin/python scripts/experiments/lipschitz.py --robot anymal_c [--lambda 0.002]
"""

from __future__ import annotations

import json

from _common import ROBOTS, RUNS, campaign, fmt, locokit, parser, train_adversary, write


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--lambda", dest="lam", type=float, help="λ of the regularised adversary (default: the config's)")
    args = p.parse_args()
    r, log, data, rows = ROBOTS[args.robot], [], {}, []
    trials = 100 if args.quick else args.trials
    for label, lam in (("λ = 0", 0.0), ("λ > 0", args.lam)):
        name = f"lipschitz_{args.robot}_{'zero' if lam == 0.0 else 'reg'}"
        overrides = () if lam is None else ("--lipschitz", lam)
        contract = train_adversary(r["attack"], name, log=log, quick=args.quick, overrides=overrides)
        batch = RUNS / name / "eval.json"
        locokit("eval-adversary", "--config", r["attack"], "--adversary", contract, "--json", batch, log=log)
        ev = json.loads(batch.read_text())
        res = campaign(r["run"], str(contract), trials, RUNS / name / "campaign.json", log=log)
        line = json.loads((RUNS / name / "run" / "progress.jsonl").read_text().splitlines()[-1])
        used = json.loads((RUNS / name / "run" / "config.json").read_text())["algorithm"]["lipschitz_coef"]
        data[label] = {"lambda": used, "batch": ev, "campaign": {k: v for k, v in res.items() if k != "results"},
                       "last_iteration": line}
        rows.append([f"λ = {used:g}", f"{line['lipschitz_bound']:.3g}", f"{res['fall_rate']:.1%}",
                     fmt(res["time_to_fall_mean_s"]), f"{ev['mean_abs_delta']:.4f}", f"{ev['high_freq_share']:.2%}"])
    write(f"lipschitz_{args.robot}", f"Lipschitz regularisation: λ = 0 against λ > 0 ({args.robot})",
          ["adversary", "Π‖W_i‖∞", "campaign fall rate", "time to fall (s)", "mean abs Δ per tick (of range)",
           "energy above 5 Hz"], rows, log=log, data=data, quick=args.quick,
          notes=f"Same config and seed; only λ differs. Fall rate: {trials} campaign trials. Smoothness: the applied "
          "attack (after the envelope) in 256 batch-environment episodes, per output normalised by its range; the "
          "spectral share is of the mean-removed signal over each episode.")


if __name__ == "__main__":
    main()
