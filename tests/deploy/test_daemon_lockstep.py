"""The daemon on the A1 in lockstep: stands, is deterministic, obeys the mode machine, damps on faults."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bus import topics
from bus.messages import Event, ModeRequest, SensorFrame, TwistCommand
from deploy.config import load_run_config
from deploy.daemon import Daemon
from deploy.stack import build_stack

A1 = Path(__file__).resolve().parents[2] / "configs" / "a1_sim.toml"


@pytest.fixture(scope="module")
def cfg():
    return load_run_config(A1)


def _run(cfg, duration_s, *, seed=0, mode="stand", before_tick=None, taps=()):
    stack = build_stack(cfg, lockstep=True, seed=seed)
    try:
        daemon = Daemon(cfg, stack, target_mode=mode)
        for prefix, callback in taps:
            stack.transport.tap(prefix, callback)
        if before_tick is None:
            return daemon, daemon.run(duration_s)
        # drive tick by tick so the test can act between ticks
        summary = None
        n = round(duration_s / cfg.daemon.control_period_s)
        t0 = stack.clock.now()
        daemon._request(mode, "test")
        for k in range(n):
            stack.clock.sleep_until(t0 + k * cfg.daemon.control_period_s)
            before_tick(daemon, stack, k)
            daemon.tick(stack.clock.now())
        return daemon, summary
    finally:
        stack.close()


def test_a1_stands_for_20_s_within_2_cm_of_its_standing_height(cfg):
    daemon, s = _run(cfg, 20.0)
    h = s["base_height_m"]
    assert not s["fell"]
    assert 0.2 < h["standing"] < 0.35
    assert h["stand_max_deviation"] < 0.02
    assert h["stand_samples"] > 800
    assert [e["kind"] for e in s["events"]] == ["mode"]  # idle -> stand, nothing else
    assert daemon.mode == "stand"


def test_two_lockstep_runs_with_one_seed_are_bit_identical(cfg):
    def record(sink):
        return ("locokit/a1/sensors", lambda key, payload: sink.append(payload))

    a, b, c = [], [], []
    _run(cfg, 3.0, seed=7, taps=[record(a)])
    _run(cfg, 3.0, seed=7, taps=[record(b)])
    _run(cfg, 3.0, seed=8, taps=[record(c)])
    assert len(a) == 150 and a == b
    assert a != c  # the seed does reach the sensor noise


def test_simulated_clock_does_not_drift_over_10000_ticks(cfg):
    starts = []
    _, s = _run(cfg, 0.02 * 10_000, mode="idle",
                taps=[("locokit/a1/status", lambda key, payload: starts.append(payload))])
    from bus.codec import decode
    from bus.messages import Status

    times = np.array([decode(Status, p).t for p in starts])
    assert s["ticks"] == 10_000
    np.testing.assert_array_equal(times, np.arange(10_000) * 0.02)


def test_a_daemon_started_in_idle_stays_idle_without_refusing_itself(cfg):
    daemon, s = _run(cfg, 0.2, mode="idle")
    assert daemon.mode == "idle"
    assert s["events"] == []   # a "refused mode idle: already in idle" event at start-up until 2026-12-25


def test_damp_is_left_only_by_an_operator_reset(cfg):
    events: list[Event] = []
    key = topics.key("a1", "mode")

    def operator(daemon, stack, k):
        requests = {10: "damp", 20: "stand", 30: "walk", 40: "reset", 50: "stand"}
        if k in requests:
            stack.transport.publish(key, ModeRequest(t=0.0, tick=k, mode=requests[k], source="test"))
        if k == 0:
            events.append(stack.transport.subscribe(topics.key("a1", "events"), Event, "all"))
        if k == 55:
            got = [(e.kind, e.rule) for e in events[0].take() if e.kind != "fall"]
            assert got == [("mode", "damp"), ("refused", "mode"), ("refused", "mode"), ("reset", "idle"),
                           ("mode", "stand")], got
            assert daemon.mode == "stand"

    daemon, _ = _run(cfg, 1.2, before_tick=operator)
    assert daemon.mode == "stand"


def test_an_exception_in_the_tick_latches_damp_with_its_cause(cfg):
    def break_bridge(daemon, stack, k):
        if k == 60:
            def broken_read() -> SensorFrame:
                raise RuntimeError("encoder board unplugged")

            stack.bridge.read = broken_read

    daemon, _ = _run(cfg, 1.5, before_tick=break_bridge)
    assert daemon.mode == "damp"
    assert daemon.trip_rule == "exception"
    trip = next(e for e in daemon.stats.events if e.kind == "trip")
    assert "encoder board unplugged" in trip.detail and trip.tick == 60


def test_damp_commands_zero_stiffness_and_positive_damping(cfg):
    commands = []

    def operator(daemon, stack, k):
        if k == 5:
            daemon._request("damp", "test")

    from bus.codec import decode
    from bus.messages import JointCommand

    _run(cfg, 0.3, before_tick=operator,
         taps=[("locokit/a1/joint_command", lambda key, p: commands.append(decode(JointCommand, p)))])
    last = commands[-1]
    assert np.all(last.kp == 0.0) and np.all(last.kd > 0.0)


def test_a_perturbation_on_the_bus_pushes_the_simulated_base(cfg):
    from bus.messages import GroundTruth, Perturbation

    def push(daemon, stack, k):
        if k == 150:  # standing by now
            stack.transport.publish(topics.key("a1", "perturbation"), Perturbation(
                t=0.0, tick=k, body="trunk", force=np.array([0.0, 25.0, 0.0]), torque=np.zeros(3)))
        if k == 160:
            stack.transport.publish(topics.key("a1", "perturbation"), Perturbation(
                t=0.0, tick=k, body="trunk", force=np.zeros(3), torque=np.zeros(3)))
        if k == 5:
            stack.transport.publish(topics.key("a1", "perturbation"), Perturbation(
                t=0.0, tick=k, body="no_such_body", force=np.zeros(3), torque=np.zeros(3)))

    truths = []
    from bus.codec import decode

    daemon, _ = _run(cfg, 3.6, before_tick=push,
                     taps=[("locokit/a1/truth", lambda key, p: truths.append(decode(GroundTruth, p)))])
    vy = np.array([t.base_lin_vel_world[1] for t in truths])
    assert abs(vy[140:150]).max() < 0.02          # still before the push
    assert vy[150:165].max() > 0.05                # 25 N for 0.2 s pushes it sideways
    refused = [e for e in daemon.stats.events if e.kind == "refused"]
    assert refused and "no_such_body" in refused[0].detail and refused[0].rule == "perturbation"


def test_a_malformed_or_nan_twist_is_counted_and_dropped_and_the_robot_walks_on(cfg):
    # JSON's null decodes to NaN; as a twist it would reach the policy and the robot would damp on it
    key = topics.key("a1", "twist")

    def operator(daemon, stack, k):
        if k == 110:   # stood up by now
            stack.transport.publish(topics.key("a1", "mode"), ModeRequest(t=0.0, tick=k, mode="walk", source="test"))
            stack.transport.publish(key, TwistCommand(t=0.0, tick=k, vx=0.3, vy=0.0, wz=0.0, source="test"))
        if k == 130:
            stack.transport.publish_payload(key, b'{"t": 0, "tick": 0, "vx": null, "vy": 0, "wz": 0}')
            stack.transport.publish_payload(key, b"not json")
            stack.transport.publish_payload(topics.key("a1", "perturbation"),
                                            b'{"t": 0, "tick": 0, "body": "trunk", "force": [null, 0, 0], '
                                            b'"torque": [0, 0, 0]}')

    daemon, _ = _run(cfg, 4.0, before_tick=operator)
    assert daemon.mode == "walk" and daemon.twist.tolist() == [0.3, 0.0, 0.0]
    assert daemon.malformed_messages() == {"twist": 2, "mode": 0, "operator": 0, "heartbeat": 0, "perturbation": 1,
                                           "attack": 0}


def test_an_estop_lost_from_an_overflowing_mode_inbox_is_still_obeyed_and_the_overflow_counted(cfg):
    # found by fuzzing (2026-12-25): a damp request then 10,000 walk requests before one tick; the inbox kept the
    # newest 10,000, the damp was dropped in silence and the robot walked on
    from bus.transport import ALL_QUEUE_LIMIT

    key = topics.key("a1", "mode")

    def flood(daemon, stack, k):
        if k == 110:
            stack.transport.publish(key, ModeRequest(t=0.0, tick=k, mode="walk", source="test"))
        if k == 130:
            stack.transport.publish(key, ModeRequest(t=0.0, tick=k, mode="damp", source="anyone"))
            for _ in range(ALL_QUEUE_LIMIT):
                stack.transport.publish(key, ModeRequest(t=0.0, tick=k, mode="walk", source="test"))

    daemon, _ = _run(cfg, 2.8, before_tick=flood)
    assert daemon.mode == "damp"
    assert daemon.overflowed_messages() == {"twist": 0, "mode": 1, "operator": 0, "perturbation": 0}


def test_a_flood_of_refused_requests_is_summarised_in_one_event_not_one_each(cfg):
    # found by fuzzing (2026-12-25): 10,000 refused requests in one tick made 10,000 events, and a 0.25 s tick
    from bus.messages import OperatorRequest
    from deploy.daemon import REFUSED_EVENTS_PER_TICK

    def flood(daemon, stack, k):
        if k == 60:
            for _ in range(10_000):
                stack.transport.publish(topics.key("a1", "operator"),
                                        OperatorRequest(t=0.0, tick=k, action="release", source="nobody"))

    daemon, _ = _run(cfg, 1.5, before_tick=flood)
    refused = [e for e in daemon.stats.events if e.kind == "refused"]
    assert len(refused) == REFUSED_EVENTS_PER_TICK + 1 and daemon.mode == "stand"
    assert refused[-1].rule == "flood" and refused[-1].detail.startswith(f"{10_000 - REFUSED_EVENTS_PER_TICK} more")


def test_two_consoles_with_one_id_trip_the_heartbeat_rule(cfg):
    from bus.messages import Heartbeat, OperatorRequest

    def consoles(daemon, stack, k):
        tr = stack.transport
        if k == 60:
            tr.publish(topics.key("a1", "operator"), OperatorRequest(t=0.0, tick=k, action="claim", source="pad"))
        if k >= 60:   # each console beats every tick, counting from its own start
            tr.publish(topics.key("a1", "heartbeat"), Heartbeat(t=0.0, tick=k, source="pad", seq=k - 60))
            if k >= 70:
                tr.publish(topics.key("a1", "heartbeat"), Heartbeat(t=0.0, tick=k, source="pad", seq=k - 70))

    daemon, _ = _run(cfg, 2.0, before_tick=consoles)
    trips = [e for e in daemon.stats.events if e.kind == "trip"]
    assert daemon.mode == "damp" and trips and trips[0].rule == "heartbeat"
    assert "two consoles send heartbeats as 'pad'" in trips[0].detail
