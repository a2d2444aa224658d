"""Every injected fault ends in damping within two ticks of its detection rule, naming the motor or bus;
the operator's reset is refused while the cause persists and clears the bridge's latch once it is gone.

The daemon runs on the wall clock (in-process bus, ekf estimator, stand mode) against the in-process
emulator on `virtual` buses; the fault starts at a known tick and the trip event is looked up.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bus import topics
from bus.inproc import InProcessTransport
from bus.messages import Event, ModeRequest
from deploy.clock import WallClock
from deploy.daemon import Daemon, Stack
from deploy.rt_publisher import InlinePublisher
from deploy.stack import make_estimator, make_watchdog
from hw_bridge.fault_injection import InjectedFault
from tests.hw_bridge.rig import POLL_LEADS, Rig, eventually

PERIOD = 0.02


class Run:
    """A rig with the daemon on it; `ticks(n)` runs n ticks; events are collected."""

    def __init__(self, **can_overrides) -> None:
        # The IMU's stale rule (50 ms in a1_hw.toml) is not what these tests look at, and a loaded host can stall
        # the emulator's thread past it (129 ms once, at the second tick): here it allows 0.25 s.
        self.rig = Rig(imu_stale_s=0.25, **({"shutdown_damping_s": 0.05} | can_overrides))
        cfg = self.rig.cfg
        self.transport = InProcessTransport()
        self.events: list[Event] = []
        self.transport.subscribe(topics.key(cfg.robot_id, "events"), Event, "all").listener = self.events.append
        self.rig.bridge.open()
        self.rig.bridge.activate()
        stack = Stack(bridge=self.rig.bridge, clock=WallClock(), transport=self.transport, truth=None, policy=None,
                      estimator=make_estimator(cfg), publish_inputs=True, lockstep=False,
                      watchdog=make_watchdog(cfg))
        stack.monitor = InlinePublisher(self.transport)
        self.daemon = Daemon(cfg, stack, target_mode="stand")

    def ticks(self, n: int) -> None:
        self.daemon.run(n * PERIOD)

    def trips(self) -> list[Event]:
        return [e for e in self.events if e.kind == "trip"]

    def damped_on_the_motors(self, unreachable: tuple[str, ...] = ()) -> bool:
        """Every motor acts on damping (kp 0, kd > 0); one the bridge cannot reach (dead, or on a bus that is off)
        at least on no stiffness (limp on its firmware timeout)."""
        emu = self.rig.emulator
        now = emu._now()
        return all(sp[2] == 0.0 and (sp[3] > 0 or j in unreachable)
                   for j, sp in ((j, fw.effective(now)) for j, fw in emu.firmware.items()))

    def close(self) -> None:
        self.rig.close()
        self.transport.close()


LEADS = pytest.mark.parametrize("lead", POLL_LEADS.values(), ids=POLL_LEADS.keys())
POLL_AHEAD_S = POLL_LEADS["poll_ahead"]


@pytest.fixture(params=POLL_LEADS.values(), ids=POLL_LEADS.keys())
def run(request):
    """Both ways the daemon polls: in the tick's read(), and ahead of the tick (`poll_lead_s`, a1_hw.toml's)."""
    r = Run(poll_lead_s=request.param)
    yield r
    r.close()


def on_a_steady_host(lead: float, scenario, attempts: int = 3) -> None:
    """`scenario(run)` on a fresh Run; a failure counts only if the emulator kept up with the wall clock. A VM that
    stalls the emulator past 20 ms (its skipped physics steps) makes its replies late, which the bridge rightly
    takes for a fault, so that attempt is run again; every attempt stalled: skipped."""
    for _ in range(attempts):
        r = Run(poll_lead_s=lead)
        try:
            scenario(r)
            return
        except AssertionError:
            if r.rig.emulator.report.skipped_steps == 0:
                raise
        finally:
            r.close()
    pytest.skip(f"the host stalled the emulator in each of {attempts} attempts")


CASES = [
    # (fault, what the trip names, ticks from onset to the detection rule firing)
    (InjectedFault("drop", "FR_calf_joint", 0.0), "motor FR_calf_joint (bus leg_fr, id 3): no reply", 2),
    # Replies carry no sequence number; each must come within the timeout of its own frame (docs/hardware.md,
    # Faults). 10 ms (the emulator's default): just past the reply timeout. 30 ms: a reply still owed when the
    # window ends. 50 ms: more than two ticks. (tests/hw_bridge/test_late_replies.py sweeps delays on an exact clock.)
    (InjectedFault("delay", "FL_thigh_joint", 0.0, param=10.0), "motor FL_thigh_joint (bus leg_fl, id 2): no reply",
     2),
    (InjectedFault("delay", "FL_thigh_joint", 0.0, param=30.0), "motor FL_thigh_joint (bus leg_fl, id 2): no reply",
     2),
    (InjectedFault("delay", "FL_thigh_joint", 0.0, param=50.0), "motor FL_thigh_joint (bus leg_fl, id 2): no reply",
     2),
    (InjectedFault("corrupt", "RR_hip_joint", 0.0), "motor RR_hip_joint (bus leg_rr, id 1): no reply", 2),
    (InjectedFault("silent", "RL_thigh_joint", 0.0), "motor RL_thigh_joint (bus leg_rl, id 2): no reply", 2),
    (InjectedFault("duplicate", "FR_hip_joint", 0.0), "motor FR_hip_joint (bus leg_fr, id 1): ", 1),
    (InjectedFault("wrong_id", "FL_calf_joint", 0.0, param=9.0), "bus leg_fl: a reply from motor id 9", 1),
    (InjectedFault("busoff", "leg_rr", 0.0), "bus leg_rr: bus-off", 1),
]


@pytest.mark.parametrize(("fault", "named", "rule_ticks"), CASES,
                         ids=[c[0].kind + (f"_{c[0].param:g}ms" if c[0].kind == "delay" else "") for c in CASES])
@LEADS
def test_an_injected_fault_damps_within_two_ticks_naming_the_motor(lead, fault, named, rule_ticks):
    on_a_steady_host(lead, lambda run: _fault_damps(run, fault, named, rule_ticks))


def _fault_damps(run: Run, fault: InjectedFault, named: str, rule_ticks: int) -> None:
    run.ticks(10)
    assert run.trips() == [] and run.daemon.mode == "stand", run.trips()   # (a loaded host can be slower than 10 ms)
    since = run.rig.emulator.since_enabled()
    onset_tick = run.daemon.tick_count
    run.rig.emulator.inject(dataclasses.replace(fault, start_s=since))
    run.ticks(8)
    trips = run.trips()
    assert trips, f"no trip after {fault}"
    trip = trips[0]
    assert trip.rule == "bridge_fault" and named in trip.detail
    if fault.kind == "duplicate":
        assert "more replies than frames sent (a duplicated reply" in trip.detail
    # The rule fires on the `rule_ticks`-th tick that sees the fault; the daemon damps in that same tick.
    assert trip.tick - onset_tick <= rule_ticks + 1
    assert run.daemon.mode == "damp"
    assert run.rig.bridge.latched
    motors = run.rig.cfg.can.motors
    unreachable = tuple(j for j in motors if fault.target in (j, motors[j].bus) and fault.kind in ("silent", "busoff"))
    assert eventually(lambda: run.damped_on_the_motors(unreachable))


@LEADS
def test_one_lost_reply_costs_one_miss_and_no_fault(lead):
    """The unanswered frame is given up, so the count of owed replies does not stay one off for good. (One reply
    is taken off the bus before the bridge sees it: the emulator's drop fault works by time, not by frame.)"""
    on_a_steady_host(lead, _one_lost_reply)


def _one_lost_reply(run: Run) -> None:
    run.ticks(10)
    bridge = run.rig.bridge
    joint = "RR_thigh_joint"
    i = bridge.joint_names.index(joint)
    take, lost, misses = bridge.bus.take_replies, [], []

    def lose_one():
        replies = take()
        if not lost and replies[joint]:
            lost.append(replies[joint].pop(0))
        return replies
    exchange = bridge._exchange

    def counted():
        faults = exchange()
        misses.append(int(bridge._misses[i]))
        return faults
    bridge.bus.take_replies, bridge._exchange = lose_one, counted
    run.ticks(10)
    assert lost
    assert run.trips() == [] and run.daemon.mode == "stand"
    assert max(misses) == 1 and misses[-5:] == [0] * 5, misses


def test_reset_is_refused_while_the_motor_is_silent_and_clears_the_latch_once_it_answers(run):
    run.ticks(10)
    since = run.rig.emulator.since_enabled()
    run.rig.emulator.inject(InjectedFault("silent", "RR_calf_joint", since))
    run.ticks(5)
    assert run.daemon.mode == "damp"
    key = topics.key(run.rig.cfg.robot_id, "mode")
    run.transport.publish(key, ModeRequest(t=0.0, tick=0, mode="reset", source="test"))
    run.ticks(2)
    refused = [e for e in run.events if e.kind == "refused" and e.rule == "reset"]
    assert refused and "RR_calf_joint" in refused[0].detail
    assert run.daemon.mode == "damp" and run.rig.bridge.latched
    run.rig.emulator.clear_faults()   # the motor answers again
    run.ticks(3)
    assert run.rig.bridge.latched     # still damping: it needs the operator
    run.transport.publish(key, ModeRequest(t=0.0, tick=0, mode="reset", source="test"))
    run.ticks(2)
    assert run.daemon.mode == "idle" and not run.rig.bridge.latched
    run.transport.publish(key, ModeRequest(t=0.0, tick=0, mode="stand", source="test"))
    run.ticks(10)
    assert run.daemon.mode == "stand"
    assert eventually(lambda: all(fw.setpoint[2] > 0 for fw in run.rig.emulator.firmware.values()))


def test_a_latched_fault_sends_only_damping_whatever_is_asked(run):
    run.ticks(5)
    run.rig.emulator.inject(InjectedFault("duplicate", "FR_hip_joint", run.rig.emulator.since_enabled()))
    run.ticks(3)
    run.rig.emulator.clear_faults()
    bridge = run.rig.bridge
    assert bridge.latched
    cmd = run.daemon._joint_command(0.0, np.zeros(12), np.zeros(12), np.full(12, 60.0), np.full(12, 2.0))
    applied = bridge.write(cmd)
    assert np.all(applied.kp == 0.0) and np.all(applied.kd > 0.0)


def test_a_malformed_frame_is_counted_and_dropped_without_a_fault(run):
    import can

    run.ticks(5)
    bus = run.rig.emulator._buses["leg_fr"]
    bus.send(can.Message(arbitration_id=0, data=b"\x01\x02", is_extended_id=False))
    run.ticks(3)
    assert run.rig.bridge.bus.counters["leg_fr"].malformed == 1
    assert run.trips() == [] and run.daemon.mode == "stand"


def test_ctrl_c_in_the_daemon_damps_and_close_exits_motor_mode(run):
    run.ticks(5)

    def interrupt(now: float) -> None:
        raise KeyboardInterrupt

    run.daemon.stack.clock.on_advance(interrupt)
    summary = run.daemon.run(1.0)
    assert summary["ticks"] <= 6
    assert summary["interrupted"]
    assert any(e.kind == "mode" and e.rule == "damp" and "interrupted (Ctrl-C or SIGTERM)" in e.detail
               for e in run.events)
    assert eventually(run.damped_on_the_motors)
    run.rig.bridge.close()
    assert eventually(lambda: not any(fw.motor_mode for fw in run.rig.emulator.firmware.values()))


def test_with_a_poll_lead_each_tick_finds_its_state_read_and_estimated_before_it_starts():
    r = Run(poll_lead_s=POLL_AHEAD_S)
    try:
        clock, bridge, est = r.daemon.stack.clock, r.rig.bridge, r.daemon.stack.estimator
        log: list[tuple[str, float]] = []

        def logging(name, f):
            def logged(*args):
                log.append((name, clock.now()))
                return f(*args)
            return logged
        for obj, name in ((bridge, "read"), (bridge, "at_tick"), (bridge, "write"), (est, "update")):
            setattr(obj, name, logging(name, getattr(obj, name)))
        r.ticks(20)
        names = [n for n, _ in log]
        assert names[:4] == ["read", "update", "at_tick", "write"]
        assert names == names[:4] * 20   # every tick: sensed ahead, then started, then sent
        for (_, read_t), (_, tick_t) in zip(log[0::4], log[2::4], strict=True):
            assert 0 < tick_t - read_t < PERIOD
        timing = bridge.timing_samples()
        # the state's age runs from the poll, the lead before the deadline; the tick's latency from the deadline
        # (a run's first tick is due at once: no lead before it)
        assert all(age - tick > 0.001 for age, tick in zip(timing["poll_to_last_command"][-19:],
                                                            timing["tick_to_last_command"][-19:], strict=True))
        assert r.trips() == [] and r.daemon.mode == "stand"
    finally:
        r.close()


def test_a_failure_while_sensing_ahead_of_the_tick_damps_in_that_tick():
    r = Run(poll_lead_s=POLL_AHEAD_S)
    try:
        r.ticks(10)
        est = r.daemon.stack.estimator

        def broken(frame):
            raise RuntimeError("estimator broke")
        est.update = broken
        tick = r.daemon.tick_count
        r.ticks(1)
        trips = r.trips()
        assert [(e.rule, e.tick) for e in trips] == [("exception", tick)]
        assert "estimator broke" in trips[0].detail and r.daemon.mode == "damp"
        assert eventually(r.damped_on_the_motors)
    finally:
        r.close()
