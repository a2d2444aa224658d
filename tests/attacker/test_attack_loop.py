"""The attack process's loop over the in-process bus: its rate, its end, and what it observes."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from attacker.adversary_export import export_random_adversary
from attacker.attack_loop import _Observer, run_attack_loop
from attacker.envelope import EnvelopeConfig
from attacker.sources import make_source
from bus.inproc import InProcessTransport
from bus.messages import AttackFrame, SensorFrame, StateEstimate, Status, TwistCommand
from bus.topics import key
from deploy.clock import SimClock
from tests.samples import sample_message

LIMITS = EnvelopeConfig(base_force_max_n=25.0)


def _run(name: str, *, rate_hz: float = 50.0, clock=None, publish_inputs: bool = False, **kw):
    source = make_source(name, LIMITS, period_s=1.0 / rate_hz, **kw.pop("options", {}))
    with InProcessTransport() as bus:
        inbox = bus.subscribe(key("a1", "attack"), AttackFrame, "all")
        clock = clock or SimClock(start_s=10.0)
        if publish_inputs:   # what the daemon, the sim and the console put on the bus every tick
            inputs = [(key("a1", topic), sample_message(msg)) for topic, msg in
                      (("state", StateEstimate), ("sensors", SensorFrame), ("status", Status))]
            clock.on_advance(lambda t: [bus.publish(k, m) for k, m in inputs])
        report = run_attack_loop(source, bus, clock, robot_id="a1", rate_hz=rate_hz,
                                 rng=np.random.default_rng(0), **kw)
        return report, inbox.take()


def test_publishes_at_its_rate_until_its_duration_then_one_unarmed_zero_frame():
    report, frames = _run("st2", duration_s=3.0)
    assert report.stopped == "duration" and report.frames == 150 and report.missed == 0
    armed, last = frames[:-1], frames[-1]
    assert len(armed) == 150 and all(f.armed for f in armed)
    assert [f.tick for f in armed] == list(range(150))
    np.testing.assert_allclose(np.diff([f.t for f in armed]), 0.02)
    assert armed[0].t == pytest.approx(10.0)   # the frame's t is the clock's
    assert not last.armed and not np.any(last.base_force)
    forces = np.array([f.base_force for f in armed])
    assert np.all(forces[:100] == forces[0]) and np.any(forces[100] != forces[0]), "st2's 2 s schedule"


def test_a_lower_rate_publishes_fewer_frames_with_the_same_schedule():
    report, frames = _run("st4", rate_hz=10.0, duration_s=2.0)
    assert report.frames == 20
    on = [bool(np.any(f.base_force)) for f in frames[:-1]]
    assert on == [True, True] + [False] * 18   # the 0.2 s impact is two 0.1 s frames


def test_scale_multiplies_every_proposal():
    _, full = _run("constant", duration_s=0.1, options={"base_force": "0,20,0"})
    _, half = _run("constant", duration_s=0.1, scale=0.5, options={"base_force": "0,20,0"})
    np.testing.assert_array_equal(half[0].base_force, [0, 10, 0])
    assert full[0].base_force[1] == 20


class _InterruptingClock(SimClock):
    """Ctrl-C arrives while waiting for the deadline at `at_s`."""

    def __init__(self, at_s: float) -> None:
        super().__init__()
        self.at_s = at_s

    def sleep_until(self, t: float) -> float:
        if t >= self.at_s:
            raise KeyboardInterrupt
        return super().sleep_until(t)


def test_ctrl_c_and_a_stop_event_end_it_cleanly():
    report, frames = _run("st1", clock=_InterruptingClock(at_s=0.5))
    assert report.stopped == "interrupt" and report.frames == 25 and not frames[-1].armed
    stop = threading.Event()
    stop.set()
    report, frames = _run("st1", stop=stop)
    assert report.stopped == "stop" and report.frames == 0 and len(frames) == 1


class _LateClock(SimClock):
    """Comes back 0.07 s late from the deadline at 0.2 s (3 periods at 50 Hz gone)."""

    def sleep_until(self, t: float) -> float:
        late = 0.07 if abs(t - 0.2) < 1e-9 else 0.0
        super().sleep_until(t + late)
        return late


def test_a_late_tick_is_counted_and_the_schedule_skips_ahead_without_bursting():
    report, frames = _run("st2", clock=_LateClock(), duration_s=0.5)
    assert report.missed == 3 and report.frames == 25 - 3
    ticks = [f.tick for f in frames[:-1]]
    assert ticks == list(range(10)) + list(range(13, 25))


def test_a_learned_adversary_observes_the_bus_and_attacks_at_its_rate(tmp_path):
    contract = export_random_adversary(tmp_path, rng=np.random.default_rng(0), rate_hz=5.0)
    report, frames = _run("learned", duration_s=1.0, publish_inputs=True, options={"contract": contract})
    assert report.frames == 50 and report.observed == 49   # the first tick comes before anything was sent
    commands = np.array([f.command for f in frames[:-1]])
    assert np.any(commands) and np.all(np.abs(commands) <= np.array(LIMITS.command_max) + 1e-12)
    # nothing to see at tick 0, so the first decision is at tick 1; then 5 Hz: every 10th tick from t = 0
    assert not np.any(commands[0])
    changes = np.flatnonzero(np.any(np.diff(commands, axis=0) != 0, axis=1)) + 1
    np.testing.assert_array_equal(changes, [1, 10, 20, 30, 40])


def test_the_command_observed_is_the_one_the_daemon_follows():
    with InProcessTransport() as bus:
        observer = _Observer(bus, "a1")
        bus.publish(key("a1", "state"), sample_message(StateEstimate))
        bus.publish(key("a1", "sensors"), sample_message(SensorFrame))
        bus.publish(key("a1", "twist"), dataclasses.replace(sample_message(TwistCommand), vx=1.0))
        assert observer.latest() is None   # no status from the daemon yet: a twist on the bus may be refused
        status = sample_message(Status)
        bus.publish(key("a1", "status"), status)
        np.testing.assert_array_equal(observer.latest().command, status.twist)
        bus.publish(key("a1", "status"), dataclasses.replace(status, twist=np.full(3, np.nan)))   # an older daemon
        assert observer.latest() is None


def test_a_learned_adversary_with_nothing_on_the_bus_proposes_zero(tmp_path):
    contract = export_random_adversary(tmp_path, rng=np.random.default_rng(0))
    report, frames = _run("learned", duration_s=0.2, options={"contract": contract})
    assert report.observed == 0 and report.frames == 10
    assert not any(np.any(f.command) or np.any(f.base_force) for f in frames)
