"""The operator console: keys in, messages out over an in-process bus; the link, the ramp and the gamepad logic."""

from __future__ import annotations

import asyncio
import errno
import itertools
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from bus.inproc import InProcessTransport
from bus.messages import Event, Heartbeat, ModeRequest, OperatorRequest, Status, TwistCommand
from deploy.console import gamepad as pad
from deploy.console.app import ConsoleApp
from deploy.console.link import ConsoleLink, LinkOptions
from deploy.console.twist import ZERO, Twist, TwistLimits, nudge, ramp

RANGES = {"lin_vel_x": (-0.5, 1.0), "lin_vel_y": (-0.3, 0.3), "ang_vel_z": (-1.0, 1.0)}
LIMITS = TwistLimits.from_command_ranges(RANGES)
ME, OTHER = "me@host:1", "other@host:2"
ROOT = Path(__file__).resolve().parents[2]


def status(operator: str = "", mode: str = "idle", **kw) -> Status:
    fields = dict(loop_rate_hz=50.0, period_error_ms=0.1, compute_ms=1.0, missed_deadlines=0, tilt_rad=0.0,
                  estimator_healthy=True, attack_armed=False)
    fields.update(kw)
    return Status(0.0, 0, mode, operator=operator, **fields)


class Bus:
    """An in-process bus with an 'all' inbox on every topic the console sends."""

    def __init__(self) -> None:
        self.tr = InProcessTransport()
        self.modes = self.tr.subscribe("locokit/a1/mode", ModeRequest, "all")
        self.ops = self.tr.subscribe("locokit/a1/operator", OperatorRequest, "all")
        self.twists = self.tr.subscribe("locokit/a1/twist", TwistCommand, "all")
        self.beats = self.tr.subscribe("locokit/a1/heartbeat", Heartbeat, "all")

    def status(self, **kw) -> None:
        self.tr.publish("locokit/a1/status", status(**kw))

    def event(self, **kw) -> None:
        self.tr.publish("locokit/a1/events", Event(t=kw.pop("t", 1.0), tick=0, **kw))

    def mode_list(self) -> list[str]:
        return [m.mode for m in self.modes.take()]

    def op_list(self) -> list[str]:
        return [o.action for o in self.ops.take()]


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def manual_link(bus: Bus, limits: TwistLimits = LIMITS, **opts) -> tuple[ConsoleLink, FakeClock]:
    clock = FakeClock()
    link = ConsoleLink(bus.tr, "a1", ME, limits, LinkOptions(**opts), clock=clock)
    link.open(start_heartbeat=False)
    return link, clock


# -- twist: the ramp and the limits -------------------------------------------------------------------------
def test_ramp_limits_the_planar_change_by_its_length_and_yaw_on_its_own():
    assert ramp(ZERO, Twist(1.0, 0.0, 0.0), 0.05, 0.5, 1.0) == Twist(0.025, 0.0, 0.0)
    diag = ramp(ZERO, Twist(1.0, 1.0, 0.0), 0.05, 0.5, 1.0)
    assert diag.vx == pytest.approx(0.025 / 2**0.5) and diag.vy == pytest.approx(0.025 / 2**0.5)
    assert ramp(ZERO, Twist(0.0, 0.0, -1.0), 0.05, 0.5, 1.0) == Twist(0.0, 0.0, -0.05)
    assert ramp(Twist(0.49, 0.0, 0.99), Twist(0.5, 0.0, 1.0), 0.05, 0.5, 1.0) == Twist(0.5, 0.0, 1.0)  # in reach


def test_nudge_clamps_to_the_ranges_and_steps_back_to_zero_exactly():
    t = ZERO
    for _ in range(15):
        t = nudge(t, LIMITS, dvx=0.1)
    assert t.vx == 1.0
    for _ in range(10):
        t = nudge(t, LIMITS, dvx=-0.1)
    assert t.vx == 0.0
    for _ in range(9):
        t = nudge(t, LIMITS, dvx=-0.1, dvy=0.1)
    assert (t.vx, t.vy) == (-0.5, 0.3)
    assert not TwistLimits().enabled and nudge(Twist(), TwistLimits(), dvx=0.1) == ZERO


# -- the link: operator role, requests, twist, heartbeat ----------------------------------------------------
def test_link_auto_claims_when_nobody_is_operator_and_is_operator_once_status_says_so():
    bus = Bus()
    link, clock = manual_link(bus)
    link.tick()
    assert link.role == "waiting" and bus.op_list() == []
    bus.status(operator="")
    link.tick()
    assert link.role == "claiming" and bus.op_list() == ["claim"]
    clock.t += 0.5
    link.tick()
    assert bus.op_list() == []  # not answered yet, but not spammed either
    clock.t += 0.6
    link.tick()
    assert bus.op_list() == ["claim"]  # retried after CLAIM_RETRY_S
    assert link.request_mode("stand") and bus.mode_list() == []  # not the operator until Status says so
    bus.status(operator=ME)
    link.tick()
    assert link.role == "operator"
    assert link.request_mode("stand") == "" and bus.mode_list() == ["stand"]


def test_link_watches_another_operator_without_claiming_but_may_always_estop():
    bus = Bus()
    link, clock = manual_link(bus)
    bus.status(operator=OTHER, mode="walk")
    for _ in range(30):
        clock.t += 0.05
        link.tick()
    assert link.role == "watcher" and bus.op_list() == []
    assert "watching" in link.request_mode("walk") and link.set_attack_armed(True) and link.nudge_target(dvx=0.1)
    assert bus.mode_list() == [] and bus.op_list() == [] and bus.twists.take() == []
    link.estop()
    assert bus.mode_list() == ["damp"]
    bus.status(operator="")  # the other operator released: a watcher does not grab control by itself
    link.tick()
    assert link.role == "unclaimed" and bus.op_list() == []
    assert link.claim() == "" and bus.op_list() == ["claim"]


def test_twist_ramps_at_the_max_rate_toward_the_clamped_target_and_only_the_operator_publishes_it():
    bus = Bus()
    link, clock = manual_link(bus, heartbeat_hz=20.0, max_accel_mps2=0.5, max_yaw_accel_radps2=1.0)
    bus.status(operator=ME, mode="walk")
    link.tick()
    for _ in range(4):
        assert link.nudge_target(dvx=0.1) == ""
    link.nudge_target(dwz=-0.2)
    bus.twists.take()
    sent = []
    for _ in range(20):
        clock.t += 0.05
        link.tick()
        sent.append(bus.twists.take())
    assert all(len(batch) == 1 and batch[0].source == ME for batch in sent)  # one per heartbeat
    vx = [b[0].vx for b in sent]
    wz = [b[0].wz for b in sent]
    assert vx[:3] == pytest.approx([0.025, 0.05, 0.075])        # 0.5 m/s^2 x 50 ms
    assert wz[:4] == pytest.approx([-0.05, -0.1, -0.15, -0.2])  # 1 rad/s^2 x 50 ms, then held at the target
    assert vx[-1] == pytest.approx(0.4) and max(vx) <= 0.4 + 1e-12
    link.estop()
    assert link.snapshot().sent == ZERO and link.snapshot().target == ZERO
    bus.status(operator=OTHER)
    link.tick()
    assert bus.twists.take() == [] and len(bus.beats.take()) > 0  # a watcher still beats, but sends no twist


def test_heartbeat_thread_beats_at_about_its_rate_and_stops_when_the_link_closes():
    bus = Bus()
    link = ConsoleLink(bus.tr, "a1", ME, LIMITS, LinkOptions(heartbeat_hz=50.0))
    link.open()
    time.sleep(0.5)
    beats = bus.beats.take()
    assert link.heartbeat_alive
    assert 15 <= len(beats) <= 30, len(beats)  # 25 expected; slack for a shared, busy machine
    assert [b.seq for b in beats] == list(range(beats[0].seq, beats[0].seq + len(beats)))
    assert all(b.source == ME and b.tick == b.seq for b in beats)
    link.close()
    assert not link.heartbeat_alive
    bus.beats.take()
    time.sleep(0.1)
    assert bus.beats.take() == []
    link.close()  # twice is fine


def test_closing_as_operator_zeroes_the_twist_then_releases():
    bus = Bus()
    link, _ = manual_link(bus)
    bus.status(operator=ME, mode="walk")
    bus.twists.take()
    link.close()
    assert [(t.vx, t.vy, t.wz) for t in bus.twists.take()] == [(0.0, 0.0, 0.0)]
    assert bus.op_list() == ["release"]


# -- the app: keys in, messages out -------------------------------------------------------------------------
def run_app(bus: Bus, scenario, ranges=RANGES, **kw) -> ConsoleApp:
    app = ConsoleApp(bus.tr, "a1", ME, ranges, LinkOptions(heartbeat_hz=50.0), refresh_hz=20.0, **kw)

    async def main() -> None:
        async with app.run_test(size=(120, 40)) as pilot:
            await scenario(pilot, app)

    asyncio.run(main())
    return app


def shown(app: ConsoleApp, widget: str) -> str:
    return str(app.query_one(f"#{widget}").content)


def test_space_sends_damp_as_operator_as_watcher_and_during_a_prompt():
    bus = Bus()

    async def scenario(pilot, app):
        await pilot.press("space")  # before any Status: still sent
        assert bus.mode_list() == ["damp"]
        bus.status(operator=ME, mode="walk")
        await pilot.press("r")
        assert "y confirms" in shown(app, "prompt")
        await pilot.press("space")
        assert bus.mode_list() == ["damp"]
        assert "y confirms" not in shown(app, "prompt")  # the e-stop also cancelled the prompt
        await pilot.press("y")
        assert bus.mode_list() == []
        bus.status(operator=OTHER, mode="walk")
        await pilot.press("space")
        assert bus.mode_list() == ["damp"]

    run_app(bus, scenario)


def test_reset_is_sent_only_after_y_and_any_other_key_cancels():
    bus = Bus()

    async def scenario(pilot, app):
        bus.status(operator=ME, mode="damp", trip_rule="tilt")
        await pilot.press("r", "n")
        await pilot.press("r", "up")
        assert bus.mode_list() == [] and app.link.snapshot().target == ZERO  # the cancelling key did nothing else
        await pilot.press("r", "y")
        assert bus.mode_list() == ["reset"]

    run_app(bus, scenario)


def test_stand_walk_and_arm_are_sent_only_by_the_operator():
    bus = Bus()

    async def scenario(pilot, app):
        bus.status(operator=OTHER, mode="idle")
        await pilot.press("s", "w", "a", "y", "r", "y")
        assert bus.mode_list() == [] and "arm_attack" not in bus.op_list()
        assert "watching" in shown(app, "operator")
        bus.status(operator=ME, mode="idle")
        await pilot.press("s", "w")
        assert bus.mode_list() == ["stand", "walk"]
        await pilot.press("a", "y")
        assert bus.op_list() == ["arm_attack"]
        bus.status(operator=ME, mode="walk", attack_armed=True)
        await pilot.press("a")  # disarming needs no confirmation
        assert bus.op_list() == ["disarm_attack"]

    run_app(bus, scenario)


def test_app_claims_at_start_when_free_and_o_y_takes_over_from_another_console():
    bus = Bus()

    async def scenario(pilot, app):
        bus.status(operator="")
        await pilot.pause(0.15)  # the heartbeat thread notices within one beat (20 ms)
        assert bus.op_list() == ["claim"]
        bus.status(operator=OTHER)
        await pilot.pause(0.1)
        await pilot.press("o", "n")
        assert bus.op_list() == []
        await pilot.press("o")
        assert "take over from other@host:2" in shown(app, "prompt")
        await pilot.press("y")
        assert bus.op_list() == ["take_over"]

    run_app(bus, scenario)


def test_arrow_keys_move_a_clamped_target_and_the_operator_sends_it_ramped():
    bus = Bus()

    async def scenario(pilot, app):
        bus.status(operator=ME, mode="walk")
        await pilot.press(*["up"] * 12, "left", "z", "z", "z", "z")
        assert app.link.snapshot().target == Twist(1.0, 0.3, 0.2)
        await pilot.pause(0.3)
        twists = bus.twists.take()
        assert len(twists) > 10 and all(t.source == ME for t in twists)
        for a, b in itertools.pairwise(twists):  # never faster than 0.5 m/s^2 and 1 rad/s^2
            assert math.hypot(b.vx - a.vx, b.vy - a.vy) <= 0.5 * (b.t - a.t) + 1e-9
            assert abs(b.wz - a.wz) <= 1.0 * (b.t - a.t) + 1e-9
        assert max(t.vx for t in twists) <= 1.0 and max(t.vy for t in twists) <= 0.3
        assert twists[-1].vx > twists[0].vx  # and it does move toward the target
        assert "target vx +1.00" in shown(app, "twist")
        await pilot.press("x")
        assert app.link.snapshot().target == ZERO

    run_app(bus, scenario)


def test_without_a_policy_the_twist_is_disabled_with_a_note():
    bus = Bus()

    async def scenario(pilot, app):
        bus.status(operator=ME, mode="walk")
        await pilot.press("up", "left")
        assert app.link.snapshot().target == ZERO
        assert "twist disabled" in shown(app, "prompt") and "twist disabled" in shown(app, "twist")

    run_app(bus, scenario, ranges=None)


def test_display_shows_mode_operator_trip_cause_and_events():
    bus = Bus()

    async def scenario(pilot, app):
        assert "waiting for the daemon on locokit/a1/status" in shown(app, "connection")
        bus.event(kind="mode", rule="walk", detail="stand -> walk", t=3.0)
        bus.event(kind="trip", rule="tilt", value=0.61, threshold=0.5, detail="tilt 35 deg > 29 deg", t=4.0)
        bus.status(operator=ME, mode="damp", trip_rule="tilt", tilt_rad=0.61, watchdog=False)
        await pilot.pause(0.15)
        assert shown(app, "mode").startswith("DAMP") and app.query_one("#mode").has_class("mode-damp")
        assert "you" in shown(app, "operator")
        trip = shown(app, "trip")
        assert "tilt" in trip and "0.61" in trip and "0.5" in trip and "tilt 35 deg > 29 deg" in trip
        events = shown(app, "events")
        assert "stand -> walk" in events and events.index("trip") < events.index("stand -> walk")  # newest first
        health = shown(app, "health")
        assert "35.0 deg" in health and "watchdog OFF" in health
        await pilot.pause(0.6)  # no Status for longer than 0.5 s
        assert "no status for" in shown(app, "connection")

    run_app(bus, scenario)


def test_quit_as_operator_while_walking_asks_first_then_releases():
    bus = Bus()

    async def scenario(pilot, app):
        bus.status(operator=ME, mode="walk")
        await pilot.press("q")
        assert "quit while the robot is in walk" in shown(app, "prompt")
        await pilot.press("n")
        assert app.is_running
        await pilot.press("q", "y")

    app = run_app(bus, scenario)
    assert not app.link.heartbeat_alive
    assert bus.op_list()[-1] == "release"


# -- the gamepad --------------------------------------------------------------------------------------------
@dataclass
class Ev:
    type: int
    code: int
    value: int


def key(code: int, down: bool) -> Ev:
    return Ev(pad.EV_KEY, code, 1 if down else 0)


def test_pad_codes_are_the_kernels():
    from evdev import ecodes

    assert (pad.BTN_SOUTH, pad.BTN_EAST, pad.BTN_NORTH, pad.BTN_TR) == (
        ecodes.BTN_SOUTH, ecodes.BTN_EAST, ecodes.BTN_NORTH, ecodes.BTN_TR)
    assert (pad.EV_KEY, pad.EV_ABS, pad.ABS_X, pad.ABS_Y, pad.ABS_RX) == (
        ecodes.EV_KEY, ecodes.EV_ABS, ecodes.ABS_X, ecodes.ABS_Y, ecodes.ABS_RX)


def test_pad_releasing_the_deadman_while_walking_estops_but_not_while_standing():
    logic = pad.GamepadLogic(LIMITS)
    assert logic.feed(key(pad.BTN_NORTH, True), 0.0, "stand") == []  # walk needs the dead-man
    logic.feed(key(pad.BTN_TR, True), 0.1, "stand")
    assert [c.action for c in logic.feed(key(pad.BTN_NORTH, True), 0.2, "stand")] == ["walk"]
    out = logic.feed(key(pad.BTN_TR, False), 0.3, "walk")
    assert [c.action for c in out] == ["estop", "target"] and out[1].twist == ZERO
    logic.feed(key(pad.BTN_TR, True), 0.4, "stand")
    assert [c.action for c in logic.feed(key(pad.BTN_TR, False), 0.5, "stand")] == ["target"]
    assert [c.action for c in logic.feed(key(pad.BTN_EAST, True), 0.6, None)] == ["estop"]  # watcher too


def test_pad_sticks_give_a_clamped_target_with_a_deadzone_only_while_the_deadman_is_held():
    logic = pad.GamepadLogic(LIMITS, axis_ranges={pad.ABS_Y: (-100, 100), pad.ABS_X: (-100, 100),
                                                  pad.ABS_RX: (0, 200)})
    assert logic.feed(Ev(pad.EV_ABS, pad.ABS_Y, -100), 0.0, "walk") == []  # full forward, dead-man up
    assert logic.target == ZERO
    out = logic.feed(key(pad.BTN_TR, True), 0.1, "walk")
    assert out[0].twist == Twist(1.0, 0.0, 0.0)  # pressing the dead-man applies the held stick
    logic.feed(Ev(pad.EV_ABS, pad.ABS_Y, 100), 0.2, "walk")   # full back: the range's -0.5
    logic.feed(Ev(pad.EV_ABS, pad.ABS_X, -55), 0.3, "walk")   # half left, past the deadzone: +vy
    out = logic.feed(Ev(pad.EV_ABS, pad.ABS_RX, 105), 0.4, "walk")  # inside the deadzone of a 0..200 axis
    assert out[0].twist.vx == pytest.approx(-0.5) and out[0].twist.wz == 0.0
    assert out[0].twist.vy == pytest.approx((0.55 - 0.1) / 0.9 * 0.3)
    assert pad.stick_to_unit(32767, -32768, 32767, 0.1) == pytest.approx(1.0)


def test_pad_unplugged_estops_and_later_events_count_for_nothing():
    logic = pad.GamepadLogic(LIMITS)
    logic.feed(key(pad.BTN_TR, True), 0.0, "walk")
    out = logic.unplugged(0.1, "[Errno 19] No such device")
    assert [c.action for c in out] == ["estop"] and "gamepad lost" in out[0].reason
    assert logic.feed(key(pad.BTN_NORTH, True), 0.2, "stand") == [] and logic.target == ZERO


class UnpluggedDevice:
    """A device whose fd is readable and whose read fails as an unplugged evdev device does."""

    name = "fake pad"

    def __init__(self) -> None:
        self._r, w = os.pipe()
        os.write(w, b"x")
        os.close(w)
        self.fd = self._r

    def absinfo(self, code: int):
        raise OSError(errno.EINVAL, "no absinfo")

    def read(self):
        raise OSError(errno.ENODEV, "No such device")

    def close(self) -> None:
        os.close(self._r)


def test_pad_reader_estops_through_the_link_when_the_pad_goes_away():
    bus = Bus()
    link, _ = manual_link(bus, hold_to_run=True)
    bus.status(operator=ME, mode="walk")
    reader = pad.GamepadReader(UnpluggedDevice(), link)
    reader.start()
    reader._thread.join(timeout=2.0)
    assert bus.mode_list() == ["damp"]
    snap = link.snapshot()
    assert "gamepad lost" in snap.pad_note and snap.deadman_held is False
    assert "dead-man" in link.request_mode("walk")
    reader.close()


# -- the command ----------------------------------------------------------------------------------------------
def test_console_help_lists_the_keys_and_says_it_is_not_a_safety_rated_stop():
    from deploy.commands.console import parser

    text = parser().format_help()
    assert "--config" in text and "--gamepad" in text and "space" in text and "NOT A SAFETY-RATED E-STOP" in text


def test_console_refuses_a_heartbeat_too_slow_for_the_daemons_timeout_before_opening_anything():
    from bus.errors import ConfigError
    from deploy.commands.console import main

    with pytest.raises(ConfigError, match="heartbeat_hz"):
        main(["--config", str(ROOT / "configs/a1_sim.toml"), "--heartbeat-hz", "3"])


def test_a_nan_axis_or_target_becomes_no_command_not_a_full_stick():
    # found by fuzzing (2026-12-25): stick_to_unit(nan) gave 1.0, and clamp and ramp passed NaN through
    from deploy.console.twist import clamp

    assert pad.stick_to_unit(math.nan, -32768, 32767, 0.1) == 0.0
    limits = TwistLimits(vx=(-1.0, 1.0), vy=(-0.5, 0.5), wz=(-1.0, 1.0))
    assert clamp(Twist(math.nan, 0.2, math.inf), limits) == Twist(0.0, 0.2, 0.0)
    sent = Twist(0.3, 0.0, 0.1)
    stepped = ramp(sent, Twist(math.nan, 0.0, math.nan), 0.02, 1.0, 1.0)
    assert stepped == sent


def test_an_empty_gamepad_device_is_refused_not_taken_for_none(capsys):
    from deploy.cli import main

    # `--gamepad "$PAD"` with PAD unset opened the UI without its dead-man until 2026-12-25
    assert main(["console", "--config", "configs/a1_sim.toml", "--gamepad", ""]) == 2
    assert "--gamepad: expected a device" in capsys.readouterr().err
