"""The committed learned adversary, run by `locokit attack` over Zenoh against `locokit sim` in real time, fells
the robot (watchdog off) or trips the watchdog before the fall (watchdog on), as it did in training."""

from __future__ import annotations

import pytest

from bus.messages import Event, OperatorRequest, Status
from tests.deploy.processes import ROOT, Probe, locokit, stop, wait_for, write_config

ADVERSARY = ROOT / "configs" / "adversaries" / "a1_base_force" / "adversary.pt"
STOPS = ("fall_predict", "tilt", "ang_rate")


@pytest.mark.parametrize("watchdog", ["off", "on"])
def test_the_learned_adversary_over_the_bus_fells_the_robot_or_trips_the_watchdog(tmp_path, watchdog):
    cfg = write_config(tmp_path)
    # The A1 adversary fells the robot in 51 % of 10 s campaign episodes: 70 s of attack leave a miss about 1 %.
    sim = locokit("sim", "--config", str(cfg), "--duration", "130")
    daemon = locokit("run", "--config", str(cfg), "--duration", "120", "--twist", "0.3,0,0", "--watchdog", watchdog,
                     "--quiet")
    probe = Probe(cfg)
    attacker = None
    try:
        status, events = probe.watch("status", Status), probe.watch("events", Event)
        wait_for(lambda: bool(status) and status[-1][1].mode == "walk" and status[-1][1].tick > 150, 40,
                 "the daemon walking the robot")
        probe.publish("operator", OperatorRequest(t=0.0, tick=0, action="arm_attack", source="test"))
        wait_for(lambda: status[-1][1].attack_armed, 5, "the attack armed")
        attacker = locokit("attack", "--config", str(cfg), "--source", str(ADVERSARY), "--duration", "75")

        def ended() -> Event | None:
            for _, e in events:
                if (watchdog == "off" and e.kind == "fall") or (watchdog == "on" and e.kind == "trip"):
                    return e
            return None

        wait_for(lambda: ended() is not None, 75, "a fall" if watchdog == "off" else "a watchdog trip")
        e = ended()
        if watchdog == "on":
            assert e.rule in STOPS, e
            falls = [x for _, x in events if x.kind == "fall"]   # a damped robot may still sink onto its trunk
            assert not falls or falls[0].t > e.t, (e, falls[0])
        else:
            assert e.rule in ("base_contact", "tilt"), e
    finally:
        probe.close()
        stop(*(p for p in (attacker, daemon, sim) if p is not None))
