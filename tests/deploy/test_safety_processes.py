"""Real time, separate processes on loopback: what happens when one of them dies or freezes."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from bus.messages import Event, JointCommand, SensorFrame, Status
from tests.deploy.processes import Probe, console, locokit, stop, write_config
from tests.waiting import wait_for

PERIOD = 0.02


def standing(status: list) -> bool:
    return bool(status) and status[-1][1].mode == "stand" and status[-1][1].tick > 100


def trips(events: list) -> list[tuple[float, Event]]:
    return [(t, e) for t, e in events if e.kind == "trip"]


def test_bridge_killed_the_daemon_trips_on_stale_sensors_within_three_ticks(tmp_path):
    cfg = write_config(tmp_path)
    sim = locokit("sim", "--config", str(cfg), "--duration", "60")
    daemon = locokit("run", "--config", str(cfg), "--mode", "stand", "--duration", "30", "--quiet")
    probe = Probe(cfg)
    try:
        status, events = probe.watch("status", Status), probe.watch("events", Event)
        wait_for(lambda: standing(status), "the daemon standing the robot", 30)
        last_tick = status[-1][1].tick
        killed = time.monotonic()
        sim.kill()
        wait_for(lambda: trips(events), "a trip", 5)
        (arrived, trip), = trips(events)
        assert trip.rule == "stale_sensors", trip
        # The newest status may be one tick behind the kill, hence 3 + 1.
        assert trip.tick - last_tick <= 4 and arrived - killed <= 3 * PERIOD + 0.02, (trip, last_tick)
        wait_for(lambda: status[-1][1].mode == "damp", "damp", 1)
    finally:
        probe.close()
        stop(daemon, sim)


def test_daemon_killed_the_sim_damps_on_its_own_within_its_timeout(tmp_path):
    cfg = write_config(tmp_path)
    sim = locokit("sim", "--config", str(cfg), "--duration", "60")
    daemon = locokit("run", "--config", str(cfg), "--mode", "stand", "--duration", "30", "--quiet")
    probe = Probe(cfg)
    try:
        status, frames = probe.watch("status", Status), probe.watch("sensors", SensorFrame)
        commands = probe.watch("joint_command", JointCommand)
        wait_for(lambda: standing(status), "the daemon standing the robot", 30)
        assert np.all(commands[-1][1].kp > 0)
        killed = time.monotonic()
        daemon.kill()
        wait_for(lambda: frames[-1][1].bridge_fault != "", "the sim's own damping", 2)
        first = next(t for t, f in frames if f.bridge_fault)
        timeout = probe.cfg.robot.sim.command_timeout_s
        assert first - killed <= timeout + 0.02, first - killed
        assert "damping on its own" in frames[-1][1].bridge_fault
    finally:
        probe.close()
        stop(daemon, sim)


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGSTOP], ids=["killed", "frozen"])
def test_console_killed_or_frozen_damps_within_the_heartbeat_timeout_plus_one_tick(tmp_path, how):
    cfg = write_config(tmp_path)
    sim = locokit("sim", "--config", str(cfg), "--duration", "60")
    daemon = locokit("run", "--config", str(cfg), "--mode", "stand", "--duration", "30", "--quiet")
    probe = Probe(cfg)
    operator = console(cfg, "test-console")
    try:
        status, events = probe.watch("status", Status), probe.watch("events", Event)
        commands = probe.watch("joint_command", JointCommand)
        wait_for(lambda: standing(status) and status[-1][1].operator == "test-console",
                 "the console in charge of a standing robot", 30)
        assert np.all(commands[-1][1].kp > 0)
        signalled = time.monotonic()
        operator.send_signal(how)
        wait_for(lambda: trips(events), "a trip", 2)
        (_, trip), = trips(events)
        assert trip.rule == "heartbeat" and "test-console" in trip.detail, trip
        # The trip event is published before that tick's command is written, so the damped
        # command can reach the probe a moment after the event.
        def damped_at():
            return next((t for t, c in list(commands) if t > signalled and np.all(c.kp == 0)), None)
        wait_for(lambda: damped_at() is not None, "a damped joint command", 1)
        damped = damped_at()
        timeout = probe.cfg.robot.watchdog.heartbeat_timeout_s
        # The last heartbeat left before the signal; the bus adds about a millisecond each way.
        assert damped - signalled <= timeout + PERIOD + 0.01, damped - signalled
    finally:
        if how == signal.SIGSTOP:
            operator.send_signal(signal.SIGCONT)
        probe.close()
        stop(operator, daemon, sim)
