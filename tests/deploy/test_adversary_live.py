"""The committed learned adversary, run by `locokit attack` over Zenoh against `locokit sim` in real time, fells
the robot (watchdog off) or trips the watchdog before the fall (watchdog on), as it did in training."""

from __future__ import annotations

import numpy as np
import pytest

from bus.messages import AttackFrame, Event, OperatorRequest, Status
from tests.deploy.processes import ROOT, Probe, locokit, stop, write_config
from tests.waiting import wait_for

# ANYmal C, the paper's robot: its adversary switches the push's direction as the robot turns. The A1's holds one
# saturated diagonal push, which a robot that has turned into it sometimes walks against for good (about 1 in 15
# live runs of 73 s here, though it fells it in 20 of 20 lockstep runs at this twist).
ADVERSARY = ROOT / "configs" / "adversaries" / "anymal_c_base_force" / "adversary.pt"
TRAINED_AGAINST = ROOT / "configs" / "policies" / "anymal_c_flat" / "policy.toml"   # its attack config's `policy`
STOPS = ("fall_predict", "tilt", "ang_rate")


@pytest.mark.parametrize("watchdog", ["off", "on"])
def test_the_learned_adversary_over_the_bus_fells_the_robot_or_trips_the_watchdog(tmp_path, watchdog):
    cfg = write_config(tmp_path, "anymal_c_sim.toml")
    # It fells the robot in 76 % of 10 s campaign episodes, live in 26 of 26 runs within 13 s: 75 s leave a margin.
    # The attacker starts first, so that its start-up (torch) is over before the robot is attacked: on two cores a
    # start-up beside a walking robot can delay the sim's frames past the watchdog's stale_sensors limit.
    attacker = locokit("attack", "--config", str(cfg), "--source", str(ADVERSARY), "--duration", "110")
    sim = locokit("sim", "--config", str(cfg), "--duration", "150")
    daemon = locokit("run", "--config", str(cfg), "--policy", str(TRAINED_AGAINST), "--duration", "140", "--twist",
                     "0.3,0,0", "--watchdog", watchdog, "--quiet")
    probe = Probe(cfg)
    try:
        status, events = probe.watch("status", Status), probe.watch("events", Event)
        frames = probe.watch("attack", AttackFrame)
        wait_for(lambda: bool(status) and status[-1][1].mode == "walk" and status[-1][1].tick > 150,
                 "the daemon walking the robot", 60)
        wait_for(lambda: bool(frames), "the attacker's frames", 20)   # ignored by the daemon until armed
        np.testing.assert_allclose(status[-1][1].twist, [0.3, 0.0, 0.0])   # the command the adversary observes
        probe.publish("operator", OperatorRequest(t=0.0, tick=0, action="arm_attack", source="test"))
        wait_for(lambda: status[-1][1].attack_armed, "the attack armed", 5)

        def ended() -> Event | None:
            for _, e in events:
                if (watchdog == "off" and e.kind == "fall") or (watchdog == "on" and e.kind == "trip"):
                    return e
            return None

        try:
            wait_for(lambda: ended() is not None, "a fall" if watchdog == "off" else "a watchdog trip", 75)
        except AssertionError as exc:   # say what the attacker did: a miss and a broken path look alike
            attacker.terminate()
            out, err = attacker.communicate(timeout=20)
            pushing = sum(1 for _, f in frames if f.armed and any(abs(v) > 0 for v in f.base_force))
            raise AssertionError(f"{exc}; the probe heard {len(frames)} attack frames, {pushing} pushing; "
                                 f"events {[(e.kind, e.rule) for _, e in events]}; attacker: {out.strip()} "
                                 f"{err.strip()[-2000:]}") from None
        e = ended()
        if watchdog == "on":
            assert e.rule in STOPS, e
            falls = [x for _, x in events if x.kind == "fall"]   # a damped robot may still sink onto its trunk
            assert not falls or falls[0].t > e.t, (e, falls[0])
        else:
            assert e.rule in ("base_contact", "tilt"), e
    finally:
        probe.close()
        stop(attacker, daemon, sim)
