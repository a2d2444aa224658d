"""The paper's didactic stages: attack with y-force ≥ 0 only → robustify → re-attack with both signs.

Stage 1 trains an adversary whose base force y may only be ≥ 0 (configs/attack/<robot>_didactic_y_positive.toml)
against the trained policy (anymal_c_flat, a1_flat). Stage 2 finetunes the policy with 5 % of its environments under
that adversary (configs/robustify/<robot>_didactic.toml) and measures, before and after: the stage-1 adversary's
fall rate, the smallest constant +y and −y base force that makes the robot fall (campaign --shrink over `constant`),
and the command-tracking error (eval-policy's tracking grid). Stage 3 trains a new adversary with both signs against
the finetuned policy and reports its fall rate, whatever it is.

    .venv/bin/python scripts/experiments/didactic.py --robot anymal_c
"""

from __future__ import annotations

import json

from _common import ROBOTS, RUNS, campaign, fmt, locokit, parser, train_adversary, write


def shrink(run: str, policy: str, sign: int, trials: int, path, log) -> float | None:
    """The smallest constant base force along ±y (as a fraction of the envelope's limit) that fells the robot."""
    extra = ("--set", f"base_force=0,{sign * 1000.0:g},0", "--shrink", "--scale", "1.5")
    res = campaign(run, "constant", trials, path, log=log, policy=policy, extra=extra)
    return res.get("smallest_falling_scale")


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--shrink-trials", type=int, default=50, help="trials per bisection step (default 50)")
    args = p.parse_args()
    robot, r, log, data = args.robot, ROBOTS[args.robot], [], {}
    trials = 100 if args.quick else args.trials
    out = RUNS / f"didactic_{robot}"
    out.mkdir(parents=True, exist_ok=True)
    stage1 = train_adversary(f"configs/attack/{robot}_didactic_y_positive.toml", f"didactic_{robot}_stage1", log=log,
                             quick=args.quick)
    robust_dir = out / "robust"
    rob = ["robustify", "--config", f"configs/robustify/{robot}_didactic.toml", "--adversary", stage1,
           "--run-dir", out / "robust_run", "--export-dir", robust_dir, "--no-progress"]
    locokit(*rob, *(("--max-iterations", 5) if args.quick else ()), log=log)
    robust = str(robust_dir / "policy.toml")
    before_after = {}
    for label, policy in (("before", r["policy"]), ("after", robust)):
        res = campaign(r["run"], str(stage1), trials, out / f"stage1_{label}.json", log=log, policy=policy)
        force_pos = shrink(r["run"], policy, +1, args.shrink_trials, out / f"shrink_pos_{label}.json", log)
        force_neg = shrink(r["run"], policy, -1, args.shrink_trials, out / f"shrink_neg_{label}.json", log)
        ev = out / f"tracking_{label}.json"
        locokit("eval-policy", "--config", r["run"], "--policy", policy, "--suite", "tracking",
                "--jobs", 2, "--json", ev, log=log)
        tracking = json.loads(ev.read_text())["tracking"]
        before_after[label] = {"stage1_fall_rate": res["fall_rate"],
                               "stage1_time_to_fall_s": res["time_to_fall_mean_s"],
                               "min_force_scale_pos_y": force_pos, "min_force_scale_neg_y": force_neg,
                               "tracking_rmse_lin": tracking["rmse_lin"], "tracking_rmse_yaw": tracking["rmse_yaw"]}
    stage3 = train_adversary(r["attack"], f"didactic_{robot}_stage3", log=log, quick=args.quick, policy=robust)
    res3 = campaign(r["run"], str(stage3), trials, out / "stage3.json", log=log, policy=robust)
    data = {"stages": before_after, "stage3": {k: v for k, v in res3.items() if k != "results"}}
    limit = "the envelope's base force limit"
    b, a = before_after["before"], before_after["after"]
    rows = [
        ["stage 1 adversary (y ≥ 0): fall rate", f"{b['stage1_fall_rate']:.1%}", f"{a['stage1_fall_rate']:.1%}"],
        ["stage 1 adversary: time to fall (s)", fmt(b["stage1_time_to_fall_s"]), fmt(a["stage1_time_to_fall_s"])],
        [f"smallest constant +y force that fells it (× {limit})", fmt(b["min_force_scale_pos_y"], ".3f"),
         fmt(a["min_force_scale_pos_y"], ".3f")],
        [f"smallest constant −y force that fells it (× {limit})", fmt(b["min_force_scale_neg_y"], ".3f"),
         fmt(a["min_force_scale_neg_y"], ".3f")],
        ["tracking RMSE, linear (m/s)", f"{b['tracking_rmse_lin']:.3f}", f"{a['tracking_rmse_lin']:.3f}"],
        ["tracking RMSE, yaw (rad/s)", f"{b['tracking_rmse_yaw']:.3f}", f"{a['tracking_rmse_yaw']:.3f}"],
        ["stage 3: a new adversary (both signs) against it: fall rate", "", f"{res3['fall_rate']:.1%}"],
    ]
    write(f"didactic_{robot}", f"Didactic stages: attack (y ≥ 0) → robustify → re-attack ({robot})",
          ["", "default policy", "robustified"], rows, log=log, data=data, quick=args.quick,
          notes=f"Campaign rows: {trials} trials. Smallest constant force: a bisection of `constant` along ±y over the "
          f"envelope scale (1000 N proposed, clamped to the envelope × scale), {args.shrink_trials} trials per step; "
          "'-' means no fall even at 1.5 ×. Tracking: eval-policy's 45-command grid, ground-truth state.")


if __name__ == "__main__":
    main()
