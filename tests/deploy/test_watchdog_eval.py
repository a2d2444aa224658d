"""eval-watchdog: shadow trips against the falls of the same trials."""

from __future__ import annotations

import dataclasses

from deploy.config import load_run_config
from deploy.watchdog_eval import WatchdogEvalSettings, evaluate_watchdog, summarise
from tests.deploy.processes import ROOT


def test_summary_counts_false_trips_caught_and_late_falls():
    trip = (5.0, "fall_predict", 41.0, 40.0, "tilt rising")
    results = [
        {"group": "walk", "seed": 0, "fell": False, "trip": trip, "lead_s": None},        # a false trip
        {"group": "walk", "seed": 1, "fell": False, "trip": None, "lead_s": None},
        {"group": "push", "seed": 2, "fell": True, "trip": trip, "lead_s": 0.14},         # caught
        {"group": "push", "seed": 3, "fell": True, "trip": trip, "lead_s": 0.06},         # late
        {"group": "push", "seed": 4, "fell": True, "trip": None, "lead_s": None},         # missed
    ]
    s = summarise(results)
    assert (s["trials"], s["falls"], s["false_trips"], s["caught"]) == (5, 3, 1, 1)
    assert s["caught_by_rule"] == {"fall_predict": 1}
    assert [m["seed"] for m in s["late_or_missed"]] == [3, 4]
    assert s["lead_s_min"] == 0.06 and s["false_trip_details"][0]["rule"] == "fall_predict"


def test_pushes_past_the_bound_fell_the_robot_and_the_shadow_watchdog_catches_them_early():
    cfg = load_run_config(ROOT / "configs" / "a1_sim.toml", estimator="truth")
    settings = WatchdogEvalSettings(walks=0, push_trials=2, push_scales=(4.0,), push_s=4.0)
    r = evaluate_watchdog(cfg, settings)
    o = r["overall"]
    assert o["trials"] == 4 and o["falls"] >= 2, r["trials"]
    assert o["caught"] == o["falls"] and o["lead_s_min"] >= 0.1
    assert all(t["trip"] is not None for t in r["trials"] if t["fell"])
    # the trials run with the watchdog off, whatever the config says
    assert r["watchdog"] == dataclasses.asdict(cfg.robot.watchdog)
