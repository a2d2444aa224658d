"""The watchdog in the daemon (lockstep, in-process bus): same-tick damping, latching, reset, operator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bus import topics
from bus.errors import ConfigError
from bus.messages import Event, Heartbeat, JointCommand, ModeRequest, OperatorRequest, Status, TwistCommand
from deploy.config import load_run_config
from deploy.policy_eval import DaemonSession
from tests.deploy.test_realtime import ROOT

A1 = ROOT / "configs" / "a1_sim.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_run_config(A1, estimator="truth")


class Bus:
    """The test's handle on a session's in-process bus."""

    def __init__(self, session: DaemonSession) -> None:
        self.s = session
        tr, rid = session.stack.transport, session.cfg.robot_id
        self.events = tr.subscribe(topics.key(rid, "events"), Event, "all")
        self.commands = tr.subscribe(topics.key(rid, "joint_command"), JointCommand, "all")
        self.status = tr.subscribe(topics.key(rid, "status"), Status, "latest")

    def send(self, topic: str, msg_type, **fields) -> None:
        msg = msg_type(t=self.s.now(), tick=self.s.daemon.tick_count, **fields)
        self.s.stack.transport.publish(topics.key(self.s.cfg.robot_id, topic), msg)

    def trips(self) -> list[Event]:
        return [e for e in self.events.take() if e.kind == "trip"]


def walk(s: DaemonSession, seconds: float = 1.0) -> None:
    s.twist((0.3, 0.0, 0.0))
    s.run(s.cfg.robot.stand.ramp_s + seconds, keep=False)
    assert s.daemon.mode == "walk"


def fall_run(watchdog: str, force_n: float = 90.0) -> dict:
    """Walk 0.4 m/s, then a lateral push well past the A1's 25 N bound for 1 s (seed 0, the default ekf)."""
    cfg = load_run_config(A1, watchdog=watchdog)
    with DaemonSession(cfg, seed=0) as s:
        bus = Bus(s)
        s.twist((0.4, 0.0, 0.0))
        s.run(cfg.robot.stand.ramp_s + 2.0, keep=False)
        s.push((0.0, force_n, 0.0))
        s.truth.take()
        s.daemon.run(1.0)
        s.push((0.0, 0.0, 0.0))
        s.daemon.run(1.5)
        contact = next((m.t for m in s.truth.take() if m.base_contact), None)
        return {"fell": s.daemon.stats.fell, "fall_t": s.daemon.stats.fall_time_s, "contact_t": contact,
                "trips": bus.trips(), "status": bus.status.latest()}


def test_an_attack_that_fells_the_robot_is_stopped_at_least_100_ms_before_the_fall():
    off, on = fall_run("off"), fall_run("on")
    assert off["fell"] and off["trips"] == [] and off["status"].watchdog is False
    assert on["status"].watchdog is True and on["status"].mode == "damp"
    trip = on["trips"][0]
    assert trip.rule in ("tilt", "fall_predict", "ang_rate"), trip
    # The same seed: identical until the trip, so the off run says when the robot would have gone down.
    would_fall = min(t for t in (off["fall_t"], off["contact_t"]) if t is not None)
    assert would_fall - trip.t >= 0.1, (trip, off)


def test_a_trip_damps_in_the_same_tick_and_latches_until_a_reset_without_its_cause(cfg):
    with DaemonSession(cfg, seed=1) as s:
        bus = Bus(s)
        walk(s)
        read = s.stack.bridge.read
        fault = {"text": "motor FL_calf_joint: over temperature"}
        s.stack.bridge.read = lambda: dataclasses.replace(read(), bridge_fault=fault["text"])
        s.daemon.run(0.1)
        [trip] = bus.trips()
        assert trip.rule == "bridge_fault" and "over temperature" in trip.detail
        by_tick = {c.tick: c for c in bus.commands.take()}
        assert np.all(by_tick[trip.tick - 1].kp > 0)                          # walking
        assert np.all(by_tick[trip.tick].kp == 0) and np.all(by_tick[trip.tick].kd > 0)  # damping, same tick
        assert s.daemon.mode == "damp" and bus.status.latest().trip_rule == "bridge_fault"

        bus.send("mode", ModeRequest, mode="stand", source="test")
        s.daemon.run(0.04)
        assert s.daemon.mode == "damp"                                          # latched
        bus.send("mode", ModeRequest, mode="reset", source="test")
        s.daemon.run(0.04)
        refused = [e for e in bus.events.take() if e.kind == "refused"]
        assert s.daemon.mode == "damp" and refused[-1].rule == "reset" and "over temperature" in refused[-1].detail

        fault["text"] = ""
        bus.send("mode", ModeRequest, mode="reset", source="test")
        s.daemon.run(0.04)
        assert s.daemon.mode == "idle" and bus.status.latest().trip_rule == ""
        assert [e.kind for e in bus.events.take()] == ["reset"]


def test_a_lost_operator_heartbeat_trips_within_its_timeout_plus_one_tick(cfg):
    timeout = cfg.robot.watchdog.heartbeat_timeout_s
    with DaemonSession(cfg, seed=2) as s:
        bus = Bus(s)
        bus.send("operator", OperatorRequest, action="claim", source="console-a")
        last = 0.0
        for _ in range(int(3.5 / 0.05)):                    # 20 Hz heartbeats through the ramp and a walk
            bus.send("heartbeat", Heartbeat, source="console-a", seq=0)
            last = s.now()
            if s.daemon.mode == "stand" and s.now() > 2.1:
                bus.send("mode", ModeRequest, mode="walk", source="console-a")
            s.daemon.run(0.05)
        assert s.daemon.mode == "walk" and bus.trips() == []
        s.daemon.run(0.5)                                    # the console went quiet
        [trip] = bus.trips()
        assert trip.rule == "heartbeat" and "console-a" in trip.detail
        assert timeout <= trip.t - last <= timeout + cfg.daemon.control_period_s + 1e-9


def test_one_operator_commands_and_anyone_can_stop(cfg):
    with DaemonSession(cfg, seed=3) as s:
        bus = Bus(s)
        walk(s, 0.2)
        bus.events.take()
        bus.send("operator", OperatorRequest, action="claim", source="a")
        bus.send("heartbeat", Heartbeat, source="a", seq=0)
        s.daemon.run(0.02)
        assert bus.status.latest().operator == "a"
        bus.send("twist", TwistCommand, vx=0.5, vy=0.0, wz=0.0, source="b")
        bus.send("mode", ModeRequest, mode="stand", source="b")
        bus.send("operator", OperatorRequest, action="arm_attack", source="b")
        bus.send("heartbeat", Heartbeat, source="a", seq=1)
        s.daemon.run(0.02)
        assert s.daemon.mode == "walk" and s.daemon.refused_twists == 1 and not s.daemon.attack_armed
        np.testing.assert_array_equal(bus.status.latest().twist, [0.3, 0.0, 0.0])   # the twist it still follows
        kinds = [(e.kind, e.rule) for e in bus.events.take()]
        assert kinds == [("operator", "claim"), ("refused", "operator"), ("refused", "operator")]

        bus.send("operator", OperatorRequest, action="claim", source="b")      # refused: "a" is in charge
        bus.send("operator", OperatorRequest, action="take_over", source="b")  # an explicit takeover
        bus.send("heartbeat", Heartbeat, source="b", seq=0)
        s.daemon.run(0.02)
        refused, takeover = bus.events.take()
        assert refused.kind == "refused" and "take_over" in refused.detail
        assert takeover.kind == "operator" and takeover.rule == "takeover" and "from 'a'" in takeover.detail
        bus.send("mode", ModeRequest, mode="damp", source="a")          # the old operator can still stop it
        bus.send("heartbeat", Heartbeat, source="b", seq=1)
        s.daemon.run(0.02)
        assert s.daemon.mode == "damp" and bus.trips() == []


def test_releasing_control_while_walking_stops_the_robot(cfg):
    with DaemonSession(cfg, seed=4) as s:
        bus = Bus(s)
        walk(s, 0.2)
        bus.send("operator", OperatorRequest, action="claim", source="a")
        s.daemon.run(0.02)
        bus.send("operator", OperatorRequest, action="release", source="a")
        s.daemon.run(0.02)
        [trip] = bus.trips()
        assert trip.rule == "operator" and s.daemon.mode == "damp" and bus.status.latest().operator == ""


def test_a_non_finite_action_never_reaches_the_bridge_even_with_the_watchdog_off():
    cfg = load_run_config(A1, estimator="truth", watchdog="off")
    with DaemonSession(cfg, seed=5) as s:
        bus = Bus(s)
        walk(s, 0.2)
        s.daemon.policy.act = lambda obs: np.full(12, np.nan, dtype=np.float32)
        s.daemon.run(0.04)
        [trip] = bus.trips()
        assert trip.rule == "non_finite" and "policy action" in trip.detail
        assert all(np.all(np.isfinite(c.q_des)) and np.all(c.kp == 0) for c in bus.commands.take()[-2:])


def test_watchdog_off_is_a_config_choice_checked_at_load(tmp_path):
    assert load_run_config(A1, watchdog="off").daemon.watchdog == "off"
    with pytest.raises(ConfigError, match="--watchdog"):
        load_run_config(A1, watchdog="maybe")
