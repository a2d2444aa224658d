"""Late replies on an exact clock (tests/hw_bridge/timed_bus.py): a motor whose replies all come late trips the
bridge within a few ticks, whatever the delay, both ways the daemon polls, at a1_hw.toml's reply timeout; one lost
reply does not. Each reply must come within the timeout of its own frame, the command's too, by the interface's
receive stamp, so a late reply that lands in a later poll's window no longer passes for its answer.

A read that finds both the command's reply and its poll's missing counts two misses (two ticks' replies): a delay
of a tick plus less than the timeout, begun between a poll and its command, then trips too, where it used to cost
one miss and then realign every late reply with the frame a tick younger, each within the timeout (MIT replies
carry no sequence number)."""

from __future__ import annotations

import pytest

from tests.hw_bridge.rig import POLL_LEADS
from tests.hw_bridge.timed_bus import TimedRun

TIMEOUT_S = 0.008        # configs/a1_hw.toml
MOTOR = "FL_thigh_joint"


@pytest.fixture(params=POLL_LEADS.values(), ids=POLL_LEADS.keys())
def lead(request):
    return request.param


def _first_fault(run: TimedRun, delay_s: float, phase: float, n: int = 20) -> int | None:
    """Reads from the first whose poll is delayed to the first reporting the motor; the delay starts `phase` of a
    period after 5 ms before a tick (0: before that tick's poll; 0.15 and 0.3: between the poll and the command
    with the poll ahead and at the tick; 0.5: after the command)."""
    assert not any(run.ticks(10)), "a fault before the delay started"
    tick = run.tick_time(run.k)
    onset = tick - 0.005 + phase * run.PERIOD
    run.bus.delays[MOTOR] = (onset, delay_s)
    first_delayed = 0 if onset <= tick - run.lead else 1   # this tick's poll delayed, or only its command
    for i, fault in enumerate(run.ticks(n)):
        if fault:
            assert f"motor {MOTOR} " in fault and "no reply within the 8.0 ms reply timeout" in fault, fault
            return i - first_delayed
    return None


# 10 ms: just past the timeout; 15-17 ms: where the late reply to the command lands in the next poll's window
# and each late reply could pass for the next frame's by counting alone; 22-27 ms: a tick plus less than the
# timeout; 30 ms and more: past it; 60 ms: three ticks.
@pytest.mark.parametrize("delay_ms", [10, 12, 14, 15, 16, 17, 20, 22, 25, 27, 30, 40, 60])
@pytest.mark.parametrize("phase", [0.0, 0.15, 0.3, 0.5])
def test_replies_late_past_the_timeout_trip_within_four_reads(lead, delay_ms, phase):
    """The rule is two consecutive ticks with a reply missing or late; between 14 and 17 ms the command's late
    reply comes near the timeout after the poll, so late and on-time reads can alternate before two meet."""
    run = TimedRun(lead, TIMEOUT_S, seed=delay_ms)
    try:
        ticks = _first_fault(run, delay_ms * 1e-3, phase)
    finally:
        run.close()
    assert ticks is not None, f"{delay_ms} ms late never tripped"
    assert ticks <= 4, ticks


@pytest.mark.parametrize("delay_ms", [1, 5, 7])
def test_replies_within_the_timeout_are_on_time(lead, delay_ms):
    run = TimedRun(lead, TIMEOUT_S, seed=delay_ms)
    try:
        assert _first_fault(run, delay_ms * 1e-3, 0.0, n=30) is None
    finally:
        run.close()


def test_one_lost_reply_of_either_frame_costs_one_miss(lead):
    """The poll's reply or the command's: the miss gives up every unanswered frame, so the later replies are
    matched to their own frames again, on time."""
    run = TimedRun(lead, TIMEOUT_S)
    try:
        assert not any(run.ticks(10))
        i = run.bridge.joint_names.index(MOTOR)
        for nth in (1, 2, 1, 2):   # after a tick, the next frame is the poll, the one after it the command
            run.bus.lose(MOTOR, nth)
            misses = []
            for _ in range(4):
                assert not any(run.ticks(1))
                misses.append(int(run.bridge._misses[i]))
            assert max(misses) == 1 and misses[-1] == 0, misses
    finally:
        run.close()


def test_each_replys_latency_after_its_frame_is_reported(lead):
    """`timing_samples()["reply_latency"]`: what the timeout is judged against, by the receive stamp. The timed
    bus answers 0.4-0.8 ms after each frame (the frames of a send leave up to 0.2 ms before its end). A delay
    shows, though once frames are given up a late reply is timed against a younger frame than its own."""
    run = TimedRun(lead, TIMEOUT_S)
    try:
        run.ticks(10)
        on_time = run.bridge.timing_samples()["reply_latency"]
        assert len(on_time) >= 10 * 2 * 12 and min(on_time) >= 0.0002 and max(on_time) <= 0.0009
        run.bridge.reply_latency_s.clear()
        run.bus.delays[MOTOR] = (run.clock.t, 0.012)
        run.ticks(3)
        assert max(run.bridge.timing_samples()["reply_latency"]) > 0.005
    finally:
        run.close()
