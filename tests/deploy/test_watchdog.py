"""Each watchdog rule at its threshold trips, and just below it does not (hand-made inputs)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bus.messages import SensorFrame, StateEstimate
from deploy.operator import OperatorGate
from deploy.watchdog import JointLimits, Watchdog, WatchdogConfig, tilt_and_rate
from tests.samples import A1_JOINTS, sample_message

N = len(A1_JOINTS)
PERIOD = 0.02
LIMITS = JointLimits(lower_rad=np.full(N, -1.0), upper_rad=np.full(N, 1.0), effort_nm=np.full(N, 30.0))
CFG = WatchdogConfig()
EPS = 1e-6


def watchdog(**overrides) -> Watchdog:
    return Watchdog(dataclasses.replace(CFG, **overrides), LIMITS, A1_JOINTS, PERIOD)


def quat_about_x(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad / 2), math.sin(angle_rad / 2), 0.0, 0.0])


def estimate(tilt_rad: float = 0.0, ang_vel=(0.0, 0.0, 0.0)) -> StateEstimate:
    return dataclasses.replace(sample_message(StateEstimate), base_quat=quat_about_x(tilt_rad),
                               base_ang_vel_body=np.array(ang_vel, dtype=float))


def frame(t: float = 1.0, command_tick: int = 49, **fields) -> SensorFrame:
    base = dataclasses.replace(sample_message(SensorFrame), t=t, command_tick=command_tick,
                               q=np.zeros(N), dq=np.zeros(N), tau=np.zeros(N))
    return dataclasses.replace(base, **fields)


def motion(wd: Watchdog, est: StateEstimate, q=None, tau=None, joint_limits: bool = True):
    return wd.check_motion(est, np.zeros(N) if q is None else q, np.zeros(N) if tau is None else tau,
                           joint_limits=joint_limits)


def test_tilt_rate_is_positive_when_tilting_further_and_matches_a_finite_difference():
    q0, dt, roll_rate = 0.3, 1e-4, 1.5
    tilt, rate = tilt_and_rate(quat_about_x(q0), np.array([roll_rate, 0.0, 0.0]))
    later, _ = tilt_and_rate(quat_about_x(q0 + roll_rate * dt), np.zeros(3))
    assert tilt == pytest.approx(q0)
    assert rate == pytest.approx((later - tilt) / dt, rel=1e-3) and rate > 0
    assert tilt_and_rate(quat_about_x(-q0), np.array([roll_rate, 0.0, 0.0]))[1] < 0  # righting itself


def test_tilt_trips_at_its_threshold_and_not_just_below():
    wd = watchdog(fall_predict_tilt_deg=89.0)
    limit = math.radians(CFG.tilt_deg)
    assert motion(wd, estimate(limit - 1e-4)) is None
    trip = motion(wd, estimate(limit + EPS))
    assert trip.rule == "tilt" and trip.threshold == CFG.tilt_deg
    assert trip.value == pytest.approx(CFG.tilt_deg, abs=1e-3)


def test_fall_prediction_uses_tilt_and_its_rate_together():
    cfg = dataclasses.replace(CFG, fall_predict_tilt_deg=30.0, fall_predict_horizon_s=0.2, ang_rate_rad_s=100.0,
                              fall_predict_min_tilt_deg=12.0)
    wd = Watchdog(cfg, LIMITS, A1_JOINTS, PERIOD)
    tilt = math.radians(max(cfg.fall_predict_min_tilt_deg, 10.0)) + 0.01
    needed = (math.radians(30.0) - tilt) / 0.2   # rad/s of roll that predicts 30 deg in 0.2 s
    assert motion(wd, estimate(tilt, (needed * 0.999, 0, 0))) is None
    trip = motion(wd, estimate(tilt, (needed * 1.001, 0, 0)))
    assert trip.rule == "fall_predict" and trip.threshold == 30.0
    assert motion(wd, estimate(tilt, (-needed * 5, 0, 0))) is None      # fast, but righting itself
    # the same rate while nearly upright is a gait's sway, not a fall
    low = math.radians(cfg.fall_predict_min_tilt_deg) - 0.01
    assert motion(wd, estimate(low, (needed * 3, 0, 0))) is None


def test_angular_rate_trips_at_its_threshold_and_not_just_below():
    wd = watchdog()
    r = CFG.ang_rate_rad_s
    assert motion(wd, estimate(0.0, (0.0, 0.0, r * 0.999))) is None
    trip = motion(wd, estimate(0.0, (0.0, 0.0, r)))
    assert trip.rule == "ang_rate" and trip.value == pytest.approx(r)


def test_soft_joint_limit_trips_at_the_margin_and_names_the_joint():
    wd = watchdog(joint_limit_margin_rad=0.1)
    q = np.zeros(N)
    q[4] = 0.9 - 1e-4
    assert motion(wd, estimate(), q=q) is None
    q[4] = 0.9
    trip = motion(wd, estimate(), q=q)
    assert trip.rule == "joint_limit" and A1_JOINTS[4] in trip.detail and "upper" in trip.detail
    assert trip.threshold == pytest.approx(0.9)
    q[4], q[7] = 0.0, -0.9
    assert "lower" in motion(wd, estimate(), q=q).detail
    assert motion(wd, estimate(), q=q, joint_limits=False) is None   # during the stand ramp
    outside = watchdog(joint_limit_margin_rad=-0.15)                  # soft limits past the URDF stops
    q[7] = -1.1499
    assert motion(outside, estimate(), q=q) is None
    q[7] = -1.15
    assert motion(outside, estimate(), q=q).threshold == pytest.approx(-1.15)


def test_torque_trips_after_consecutive_saturated_ticks_only():
    wd = watchdog(torque_limit_fraction=0.9, torque_saturated_ticks=3)
    tau = np.zeros(N)
    tau[2] = -27.0                                  # 0.9 x 30 N·m
    assert motion(wd, estimate(), tau=tau) is None
    assert motion(wd, estimate(), tau=tau) is None
    below = tau.copy()
    below[2] = -26.99
    assert motion(wd, estimate(), tau=below) is None  # the run is broken: it starts again
    assert motion(wd, estimate(), tau=tau) is None
    assert motion(wd, estimate(), tau=tau) is None
    trip = motion(wd, estimate(), tau=tau)
    assert trip.rule == "torque" and A1_JOINTS[2] in trip.detail and trip.threshold == pytest.approx(27.0)


def test_stale_sensor_frame_trips_at_its_timeout():
    wd = watchdog(sensor_timeout_s=0.04)
    q = np.zeros(N)
    assert wd.check_inputs(1.00, 50, frame(t=3.0), q, q) is None
    assert wd.check_inputs(1.02, 51, frame(t=3.0, command_tick=50), q, q) is None
    assert wd.check_inputs(1.0399, 52, frame(t=3.0, command_tick=51), q, q) is None
    trip = wd.check_inputs(1.04, 52, frame(t=3.0, command_tick=51), q, q)   # the second tick without a frame
    assert trip.rule == "stale_sensors" and trip.value == pytest.approx(0.04)
    assert wd.check_inputs(1.06, 53, frame(t=3.001, command_tick=52), q, q) is None   # a new frame


def test_stale_command_at_the_bridge_trips_past_its_age():
    wd = watchdog(stale_command_s=0.1)
    q = np.zeros(N)
    # at tick 100 the bridge normally carries tick 99; 5 ticks behind that is 0.1 s
    assert wd.check_inputs(2.0, 100, frame(t=1.0, command_tick=94), q, q) is None
    trip = wd.check_inputs(2.02, 101, frame(t=1.1, command_tick=94), q, q)
    assert trip.rule == "stale_command" and trip.value == pytest.approx(0.12)
    assert "tick 94" in trip.detail


def test_bridge_fault_and_non_finite_sensors_trip():
    wd = watchdog()
    q = np.zeros(N)
    trip = wd.check_inputs(1.0, 50, frame(bridge_fault="motor FL_calf over temperature"), q, q)
    assert trip.rule == "bridge_fault" and "over temperature" in trip.detail
    bad = np.zeros(N)
    bad[5] = np.nan
    trip = wd.check_inputs(1.02, 51, frame(t=1.02, command_tick=50), bad, q)
    assert trip.rule == "non_finite" and A1_JOINTS[5] in trip.detail
    assert Watchdog.check_values("policy action", np.array([0.0, np.inf])).rule == "non_finite"
    assert Watchdog.check_values("policy action", np.zeros(12)) is None


def test_consecutive_overruns_trip_at_the_limit():
    wd = watchdog(max_consecutive_overruns=3)
    for missed in (1, 1, 0, 1, 1):
        wd.record_overrun(missed)
        assert wd.check_overruns() is None
    wd.record_overrun(2)
    trip = wd.check_overruns()
    assert trip.rule == "overrun" and trip.value == 3


def test_heartbeat_trips_at_its_timeout_once_a_console_is_in_charge():
    wd = watchdog(heartbeat_timeout_s=0.25)
    gate = OperatorGate()
    assert wd.check_heartbeat(gate.heartbeat_age(5.0), gate.operator) is None     # nobody in charge
    assert gate.request("claim", "console-a", 1.0).accepted
    gate.heard("console-a", 1.10)
    gate.heard("console-b", 1.30)                                # a watcher's heartbeat does not count
    assert wd.check_heartbeat(gate.heartbeat_age(1.10 + 0.2499), gate.operator) is None
    trip = wd.check_heartbeat(gate.heartbeat_age(1.35), gate.operator)
    assert trip.rule == "heartbeat" and "console-a" in trip.detail


def test_two_consoles_sending_heartbeats_under_one_id_are_told_apart_from_one_that_restarted():
    # found by fuzzing (2026-12-25): two consoles with one --id were both the operator, each one's heartbeat keeping
    # the other's dead-man alive
    gate = OperatorGate()
    assert gate.request("claim", "pad", 0.0).accepted
    for k, seq in enumerate([5, 6, 7, 0, 1, 2]):   # one console restarted: its seq went back once
        gate.heard("pad", 0.02 * k, seq)
    assert gate.shared_operator_id(0.2) == ""
    for k, seq in enumerate([3, 100, 4, 101, 5, 102]):   # two senders interleaved
        gate.heard("pad", 1.0 + 0.02 * k, seq)
    assert "two consoles send heartbeats as 'pad'" in gate.shared_operator_id(1.2)
    assert gate.shared_operator_id(1.2 + 3.0) == ""   # older than the window: gone
    wd = watchdog(heartbeat_timeout_s=0.25)   # the heartbeat rule trips on it, though the heartbeats are fresh
    trip = wd.check_heartbeat(gate.heartbeat_age(1.2), gate.operator, gate.shared_operator_id(1.2))
    assert trip.rule == "heartbeat" and "two consoles" in trip.detail
    assert wd.check_heartbeat(gate.heartbeat_age(1.2), gate.operator, gate.shared_operator_id(4.2)) is None


def test_reset_is_refused_while_a_condition_persists():
    wd = watchdog()
    q = np.zeros(N)

    def reasons_at(t: float, tick: int, f: SensorFrame, est: StateEstimate, heartbeat_age=None, operator=""):
        wd.check_inputs(t, tick, f, q, q)  # the daemon's tick looks at the frame before the operator's requests
        return wd.persisting(t, tick, f, est, heartbeat_age, operator)

    tilted = estimate(math.radians(CFG.tilt_deg + 5))
    reasons = reasons_at(1.00, 50, frame(t=3.00, command_tick=49), tilted)
    assert len(reasons) == 1 and reasons[0].startswith("tilt")
    assert reasons_at(1.02, 51, frame(t=3.02, command_tick=50), estimate(0.0)) == []
    reasons = reasons_at(1.2, 60, frame(t=3.02, command_tick=59), estimate(0.0), 0.3, "console-a")
    assert {r.split(":")[0] for r in reasons} == {"stale_sensors", "heartbeat"}
    reasons = reasons_at(1.22, 61, frame(t=3.2, command_tick=50, bridge_fault="CAN bus off"), estimate(0.0))
    assert {r.split(":")[0] for r in reasons} == {"bridge_fault", "stale_command"}


def test_operator_gate_one_console_in_charge():
    gate = OperatorGate()
    assert gate.accepts("script") and gate.accepts("")
    assert gate.request("arm_attack", "", 0.0).accepted          # no console yet: anyone (lockstep campaigns)
    d = gate.request("claim", "a", 1.0)
    assert d.accepted and d.rule == "claim" and gate.operator == "a"
    assert not gate.accepts("b") and gate.accepts("a")
    assert not gate.request("release", "b", 1.1).accepted
    assert not gate.request("arm_attack", "b", 1.1).accepted
    assert not gate.request("claim", "b", 1.15).accepted          # a free robot only
    d = gate.request("take_over", "b", 1.2)
    assert d.accepted and d.rule == "takeover" and "from 'a'" in d.detail and gate.operator == "b"
    assert gate.heartbeat_age(1.3) == pytest.approx(0.1)          # counted from the claim until it beats
    assert gate.request("release", "b", 1.4).accepted and gate.operator == ""
    assert not gate.request("claim", "", 1.5).accepted


def test_a_frame_without_a_finite_time_stamp_trips_non_finite():
    # NaN never equals the last stamp, so every such frame looked new and stale_sensors could never trip
    wd = watchdog()
    q = np.zeros(12)
    trip = wd.check_inputs(1.0, 50, frame(t=float("nan")), q, q)
    assert trip is not None and trip.rule == "non_finite" and "time stamp" in trip.detail
    assert any("non_finite: sensor frame time stamp" in r
               for r in wd.persisting(1.0, 50, frame(t=float("nan")), None, None, ""))


def test_config_out_of_range_is_refused_naming_the_key():
    with pytest.raises(ValueError, match="tilt_deg"):
        WatchdogConfig(tilt_deg=95.0)
    with pytest.raises(ValueError, match="heartbeat_timeout_s"):
        WatchdogConfig(heartbeat_timeout_s=0.0)
    # accepted until 2026-12-25: a timeout of minutes turns its rule off, which only --watchdog off may do
    for key in ("sensor_timeout_s", "stale_command_s", "heartbeat_timeout_s"):
        with pytest.raises(ValueError, match=f"{key}: out of range, got 1000000.0"):
            WatchdogConfig(**{key: 1e6})
    for key in ("max_consecutive_overruns", "torque_saturated_ticks"):
        with pytest.raises(ValueError, match=key):
            WatchdogConfig(**{key: 10**6})
