"""The emulator's CAN wire: replies queue on each bus from when the frames went out, the buses in parallel."""

from __future__ import annotations

import time

import can
import pytest

from hw_bridge.emulator import CanEmulator
from hw_bridge.mit_codec import EXIT_MOTOR_MODE
from hw_bridge.motor_bus import frame_time_s
from tests.hw_bridge.rig import virtual_config


@pytest.fixture
def wired():
    """An emulator on virtual buses (not started: the test turns its loop by hand) and a host on each bus."""
    cfg = virtual_config()
    emu = CanEmulator(cfg)
    emu.open()
    host = {name: can.Bus(interface="virtual", channel=b.channel) for name, b in cfg.can.buses.items()}
    yield cfg, emu, host
    for bus in host.values():
        bus.shutdown()
    emu.close()


def _poll_every_motor(cfg, host) -> tuple[float, float]:
    """Three frames on each of the four buses, interleaved as the bridge sends; the wall clock around it."""
    before = time.time()
    for k in range(1, 4):
        for name, bus in host.items():
            motor = next(m for m in cfg.can.motors.values() if m.bus == name and m.can_id == k)
            bus.send(can.Message(arbitration_id=motor.can_id, data=EXIT_MOTOR_MODE, is_extended_id=False))
    return before, time.time()


def test_replies_are_due_from_when_each_frame_was_sent_on_every_bus_at_once(wired):
    cfg, emu, host = wired
    before, after = _poll_every_motor(cfg, host)
    time.sleep(0.005)        # the emulator's one thread gets to the frames late
    emu._poll_once()
    due = {}
    for t, _, bus, _ in emu._pending:
        due.setdefault(bus, []).append(t + emu._wall_offset)
    rate = next(iter(cfg.can.buses.values())).bitrate
    exchange = frame_time_s(8, rate) + frame_time_s(6, rate)     # a frame and its reply, 250 µs at 1 Mbit/s
    assert sorted(due) == sorted(cfg.can.buses)
    for bus, times in due.items():
        # the k-th reply leaves k exchanges after the bus's first frame went out, not after the emulator read it
        for k, t in enumerate(sorted(times), start=1):
            assert before + k * exchange - 1e-6 <= t <= after + k * exchange + 1e-6, (bus, k)
    emu._send_due(emu._now())
    assert not emu._pending
    replies = {name: [] for name in host}
    for name, bus in host.items():
        while (msg := bus.recv(timeout=0.05)) is not None:
            replies[name].append(msg.data[0])
    assert all(sorted(ids) == [1, 2, 3] for ids in replies.values()), replies


def test_a_frame_stamped_on_another_clock_queues_from_when_it_was_read(wired):
    cfg, emu, host = wired
    emu._wall_offset -= 3600.0     # stamps an hour off this clock: not of the last 20 ms
    _poll_every_motor(cfg, host)
    now = emu._now()
    emu._poll_once()
    assert len(emu._pending) == 12 and all(t > now for t, *_ in emu._pending)
