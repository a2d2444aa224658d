"""The CAN bridge against the in-process emulator: start-up checks and refusals, commands, shutdown."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from bus.errors import BridgeError, ConfigError
from bus.messages import JointCommand
from hw_bridge.fault_injection import InjectedFault
from hw_bridge.imu_source import ManualImu
from hw_bridge.mit_codec import EXIT_MOTOR_MODE, special_frame, unpack_command
from tests.hw_bridge.rig import Rig, eventually, make_bridge, virtual_config


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def _command(rig, tick, kp=60.0, kd=2.0, q=None):
    names = rig.cfg.robot.joint_names
    n = len(names)
    return JointCommand(t=0.0, tick=tick, joint_names=names, q_des=rig.default_q() if q is None else q,
                        dq_des=np.zeros(n), kp=np.full(n, kp), kd=np.full(n, kd), tau_ff=np.zeros(n))


def test_open_reads_every_motor_at_the_spawn_pose_without_enabling_any(rig):
    rig.bridge.open()
    frame = rig.bridge.read()
    assert frame.bridge_fault == ""
    # direction, zero offset and gear ratio undone: the joint angles, to within one position step (0.2 mrad)
    np.testing.assert_allclose(frame.q, rig.default_q(), atol=1e-3)
    assert eventually(lambda: not any(fw.motor_mode for fw in rig.emulator.firmware.values()))


def test_a_silent_motor_refuses_start_up_before_any_motor_is_enabled():
    rig = Rig(faults=[InjectedFault("silent", "FR_calf_joint")])
    try:
        with pytest.raises(BridgeError, match=r"no motor was enabled: motor FR_calf_joint \(bus leg_fr, id 3\): no "
                                              r"reply to 3 probes"):
            rig.bridge.open()
        assert sum(fw.entered for fw in rig.emulator.firmware.values()) == 0
        rig.bridge.close()   # nothing to close: safe
    finally:
        rig.emulator.stop()


def test_start_up_lists_every_motor_out_of_its_range():
    rig = Rig()
    cfg = rig.cfg
    motors = dict(cfg.can.motors)
    for j in ("FL_hip_joint", "RR_thigh_joint"):   # expected ranges that exclude the pose the robot is in
        motors[j] = dataclasses.replace(motors[j], startup_range_rad=(1.5, 2.0))
    can = dataclasses.replace(cfg.can, motors=motors)
    bridge = make_bridge(dataclasses.replace(cfg, can=can), rig.imu, imu_wait_s=1.0)
    try:
        with pytest.raises(BridgeError) as err:
            bridge.open()
        text = str(err.value)
        assert "motor FL_hip_joint (bus leg_fl, id 1): at +0.100 rad, expected within [+1.500, +2.000]" in text
        assert "motor RR_thigh_joint (bus leg_rr, id 2): at +1.000 rad" in text
        assert sum(fw.entered for fw in rig.emulator.firmware.values()) == 0
    finally:
        rig.close()


def test_start_up_without_an_imu_reading_is_refused():
    cfg = virtual_config()
    from hw_bridge.emulator import CanEmulator

    emulator = CanEmulator(cfg).start()   # publishes its IMU nowhere
    bridge = make_bridge(cfg, ManualImu(), imu_wait_s=0.2)
    try:
        with pytest.raises(BridgeError, match=r"imu \(bus\): no reading within 0.2 s"):
            bridge.open()
    finally:
        emulator.stop()


def test_activate_enters_motor_mode_with_damping_then_commands_hold_the_pose(rig):
    rig.bridge.open()
    rig.bridge.activate()
    fws = rig.emulator.firmware.values()
    assert all(fw.motor_mode for fw in fws)
    assert eventually(lambda: all(fw.setpoint[2] == 0.0 and fw.setpoint[3] > 0 for fw in fws))   # kp 0, kd > 0
    applied = None
    # At the daemon's 50 Hz: 1 s of standing. The calves dip by up to ~0.22 rad about 0.2 s after activate()
    # and settle at ~0.08; unpaced, 50 ticks took ~0.2 s and a loaded CI machine caught the dip (0.19 rad).
    period, start = rig.cfg.daemon.control_period_s, time.monotonic()
    for k in range(50):
        frame = rig.bridge.read()
        assert frame.bridge_fault == ""
        applied = rig.bridge.write(_command(rig, k))
        time.sleep(max(0.0, start + period * (k + 1) - time.monotonic()))
    np.testing.assert_allclose(applied.kp, 60.0, rtol=2e-3)
    frame = rig.bridge.read()
    assert np.max(np.abs(frame.q - rig.default_q())) < 0.15   # standing at kp 60 (calves sag ~0.07 rad)
    assert frame.command_tick == 49


def test_a_poll_sent_ahead_of_the_tick_is_what_read_takes(rig):
    rig.bridge.open()
    rig.bridge.activate()
    sent = lambda: sum(c.sent for c in rig.bridge.bus.counters.values())   # noqa: E731
    for k in range(5):
        rig.bridge.read()
        rig.bridge.write(_command(rig, k))
    round_trips = len(rig.bridge.exchange_s)
    before = sent()
    rig.bridge.prefetch()
    assert sent() == before + 12   # one poll frame per motor, now
    frame = rig.bridge.read()
    assert sent() == before + 12 and frame.bridge_fault == ""   # read() sent nothing: it took the replies
    assert np.max(np.abs(frame.q - rig.default_q())) < 0.15   # 5 ticks, ~0.03 s: before the calves' dip
    assert len(rig.bridge.exchange_s) == round_trips   # no round trip of its own to report
    rig.bridge.write(_command(rig, 5))
    timing = rig.bridge.timing_samples()
    assert timing["poll_to_last_command"][-1] >= timing["tick_to_last_command"][-1] > 0
    rig.bridge.prefetch(0.05)   # and waits for the replies: the tick's read() finds them in
    assert all(rig.bridge.bus.replies[j] for j in rig.cfg.robot.joint_names)
    assert rig.bridge.read().bridge_fault == ""


def test_the_torque_cap_limits_the_spring_and_the_feed_forward(rig):
    rig.bridge.open()
    rig.bridge.activate()
    q = rig.bridge.read().q
    far = q + 5.0   # kp 60 x 5 rad would ask 300 N·m
    cmd = dataclasses.replace(_command(rig, 0, q=far), tau_ff=np.full(12, 100.0))
    applied = rig.bridge.write(cmd)
    cap = 33.5
    np.testing.assert_array_less(np.abs(applied.tau_ff), cap + 0.05)
    spring = np.abs(applied.kp * (applied.q_des - q)) + np.abs(applied.tau_ff)
    assert np.all(spring <= cap + 0.1)


def test_a_non_finite_command_is_refused(rig):
    rig.bridge.open()
    rig.bridge.activate()
    cmd = _command(rig, 0)
    cmd.q_des[3] = np.nan
    with pytest.raises(BridgeError, match="non-finite"):
        rig.bridge.write(cmd)


def test_close_damps_then_exits_motor_mode_and_can_be_called_twice(rig):
    rig.bridge.open()
    rig.bridge.activate()
    rig.bridge.read()
    rig.bridge.write(_command(rig, 0))
    sent: list[tuple[str, bytes]] = []
    original = rig.bridge.bus.send

    def spy(frames):
        sent.extend(frames.items())
        return original(frames)

    rig.bridge.bus.send = spy
    rig.bridge.close()
    rig.bridge.close()
    kinds = [special_frame(data) or "command" for _, data in sent]
    first_exit = kinds.index("exit_motor_mode")
    assert first_exit >= 12 * 10   # ~1 s of damping at 50 Hz before the motors are released
    for joint, data in sent[:first_exit]:
        _, _, kp, kd, _ = unpack_command(rig.cfg.can.limits(joint), data)
        assert kp == 0.0 and kd > 0.0
    assert {j for j, data in sent[first_exit:] if data == EXIT_MOTOR_MODE} == set(rig.cfg.robot.joint_names)
    assert eventually(lambda: not any(fw.motor_mode for fw in rig.emulator.firmware.values()))


def test_an_exception_inside_the_bridge_context_still_exits_motor_mode():
    rig = Rig(shutdown_damping_s=0.1)
    try:
        with pytest.raises(RuntimeError), rig.bridge:
            rig.bridge.activate()
            raise RuntimeError("the policy crashed")
        assert eventually(lambda: not any(fw.motor_mode for fw in rig.emulator.firmware.values()))
    finally:
        rig.close()


def test_config_errors_name_the_key_expected_and_got(tmp_path):
    from tests.hw_bridge.rig import ROOT

    text = (ROOT / "configs" / "a1_hw.toml").read_text()
    text = text.replace('robot = "robots/', f'robot = "{ROOT / "configs" / "robots"}/').replace(
        'policy = "policies/', f'policy = "{ROOT / "configs" / "policies"}/')
    from deploy.config import load_run_config

    cases = {
        'bus = "leg_fr"\ncan_id = 2': "motors.FR_thigh_joint.bus",   # unchanged: sanity of the replace below
        "can_id = 3\nactuator = \"ak80_9\"\ndirection = -1": "can_id",
    }
    del cases
    bad = text.replace('[can.motors.FL_calf_joint]\nbus = "leg_fl"\ncan_id = 3',
                       '[can.motors.FL_calf_joint]\nbus = "leg_fl"\ncan_id = 2')
    (tmp_path / "a.toml").write_text(bad)
    with pytest.raises(ConfigError, match=r"motors.FL_calf_joint.can_id: expected an id unique on bus 'leg_fl', "
                                          r"got 2 \(also FL_thigh_joint\)"):
        load_run_config(tmp_path / "a.toml")
    bad = text.replace("[can.motors.RL_calf_joint]", "[can.motors.RL_knee_joint]")
    (tmp_path / "b.toml").write_text(bad)
    with pytest.raises(ConfigError, match=r"missing \['RL_calf_joint'\], not URDF joints \['RL_knee_joint'\]"):
        load_run_config(tmp_path / "b.toml")
    bad = text.replace('actuator = "ak80_9"\ndirection = 1\ngear_ratio = 2.0', 'actuator = "dm_j4310"\ndirection = 1\n'
                       'gear_ratio = 2.0', 1)
    (tmp_path / "c.toml").write_text(bad)
    with pytest.raises(ConfigError, match=r"torque_limit_nm: expected <= 20 N·m \(the dm_j4310's ±10 N·m x gear_ratio"):
        load_run_config(tmp_path / "c.toml")
    bad = text.replace('estimator = "ekf"', 'estimator = "truth"')
    (tmp_path / "d.toml").write_text(bad)
    with pytest.raises(ConfigError, match='estimator: expected "ekf" with the can bridge'):
        load_run_config(tmp_path / "d.toml")
    (tmp_path / "e.toml").write_text(text)
    with pytest.raises(ConfigError, match="watchdog off is for simulation only"):
        load_run_config(tmp_path / "e.toml", watchdog="off")
    with pytest.raises(ConfigError, match="above 1 exceeds the robot's envelope"):
        load_run_config(tmp_path / "e.toml", attack_scale=2.0)


def test_a_reply_is_stamped_when_it_arrived_not_when_the_host_read_it():
    """The late-reply rule times replies by the interface's receive stamp: a reply that waited 40 ms in the
    socket while the host was busy still arrived on time."""
    import time

    import can

    from hw_bridge.mit_codec import pack_reply
    from hw_bridge.motor_bus import MotorBus

    cfg = virtual_config()
    joint = "FR_calf_joint"
    m = cfg.can.motors[joint]
    bus = MotorBus(cfg.can)
    bus.open()
    motor = can.Bus(interface="virtual", channel=cfg.can.buses[m.bus].channel)
    try:
        sent = time.monotonic()
        motor.send(can.Message(arbitration_id=cfg.can.buses[m.bus].host_id, is_extended_id=False,
                               data=pack_reply(cfg.can.limits(joint), m.can_id, 0.1, 0.0, 0.0)))
        time.sleep(0.04)
        bus.drain()
        read = time.monotonic()
        (reply,) = bus.take_replies()[joint]
        assert abs(reply.rx_time - sent) < 0.005 and read - reply.rx_time > 0.03
    finally:
        motor.shutdown()
        bus.close()


# Found by fuzzing the bridge's inputs (2026-12-25); each was accepted in silence or escaped as an exception.

def _inject(rig, bus: str, data: bytes) -> None:
    """A frame on `bus` to the host, as a motor (or a node on the bus) would send it."""
    import can

    b = rig.cfg.can.buses[bus]
    with can.Bus(interface="virtual", channel=b.channel) as node:
        node.send(can.Message(arbitration_id=b.host_id, data=data, is_extended_id=False))


def _walking(rig, ticks: int = 5):
    rig.bridge.open()
    rig.bridge.activate()
    for k in range(ticks):
        assert rig.bridge.read().bridge_fault == ""
        rig.bridge.write(_command(rig, k))
        time.sleep(rig.cfg.daemon.control_period_s)


def test_a_reply_far_beyond_the_joints_travel_is_a_fault_and_not_taken_as_its_state(rig):
    from hw_bridge.mit_codec import pack_reply

    _walking(rig)
    i = rig.cfg.robot.joint_names.index("FR_hip_joint")
    before = rig.bridge.read().q[i]
    limits = rig.cfg.can.limits("FR_hip_joint")
    _inject(rig, "leg_fr", pack_reply(limits, 1, limits.p_max, 0.0, 0.0))   # saturated: -6.25 rad at the joint
    frame = rig.bridge.read()
    # taken as the hip's angle, with no fault, and the stand's spring aimed past its stop, until now
    assert "FR_hip_joint (bus leg_fr, id 1): a reply at -6.250 rad, more than 0.25 rad beyond its travel" in \
        frame.bridge_fault
    assert abs(frame.q[i] - before) < 0.05 and rig.bridge.latched


def test_a_surplus_reply_is_not_taken_as_the_joints_state(rig):
    from hw_bridge.mit_codec import pack_reply

    _walking(rig)
    i = rig.cfg.robot.joint_names.index("FR_hip_joint")
    before = rig.bridge.read().q[i]
    limits = rig.cfg.can.limits("FR_hip_joint")
    motor = rig.cfg.can.motors["FR_hip_joint"]
    p = motor.direction * (before + 0.5 - motor.zero_offset_rad) * motor.gear_ratio   # +0.5 rad: within travel
    rig.bridge.write(_command(rig, 99))
    rig.bridge.prefetch(wait_s=0.05)   # the poll's replies are in; then one more arrives, after them
    _inject(rig, "leg_fr", pack_reply(limits, 1, p, 0.0, 0.0))
    frame = rig.bridge.read()
    assert abs(frame.q[i] - before) < 0.05   # the extra reply was the measurement (+0.5 rad) until now


def test_a_flood_of_frames_is_one_counted_fault_and_the_read_keeps_its_deadline(rig):
    import can

    _walking(rig)
    b = rig.cfg.can.buses["leg_fr"]
    with can.Bus(interface="virtual", channel=b.channel) as node:
        for _ in range(10_000):
            node.send(can.Message(arbitration_id=0x7A, data=b"\x00" * 8, is_extended_id=False))
    t0 = time.monotonic()
    fault = rig.bridge.read().bridge_fault
    assert time.monotonic() - t0 < 0.5
    # 10,000 copies of one message, 810 kB of fault text, until now
    assert len(fault) < 2000 and "a frame from unexpected standard id 0x7a" in fault and "(x" in fault


@pytest.mark.parametrize("age_s, quat, why", [(1.0, [1.0, 0, 0, 0], r"only stale readings \(the newest \d+ ms old\)"),
                                             (0.0, [np.nan, 0, 0, 0], "only non-finite readings")])
def test_a_stale_or_non_finite_imu_reading_refuses_start_up(age_s, quat, why):
    from hw_bridge.emulator import CanEmulator

    cfg = virtual_config()
    emulator = CanEmulator(cfg).start()   # publishes its IMU nowhere: the one reading is the test's
    imu = ManualImu(clock=lambda: time.monotonic() - age_s)
    imu.put(np.array(quat), np.zeros(3), np.array([0, 0, 9.81]))
    bridge = make_bridge(cfg, imu, imu_wait_s=0.2)
    try:
        with pytest.raises(BridgeError, match=rf"imu \(bus\): {why} within 0.2 s"):
            bridge.open()   # opened, and enabled every motor, until now
        assert sum(fw.entered for fw in emulator.firmware.values()) == 0
    finally:
        emulator.stop()


def test_two_motors_on_one_id_refuse_start_up():
    rig = Rig(faults=[InjectedFault("duplicate", "FR_hip_joint")])
    try:
        with pytest.raises(BridgeError, match=r"FR_hip_joint \(bus leg_fr, id 1\): \d+ more replies than probes"):
            rig.bridge.open()   # opened, and enabled every motor, until now
        assert sum(fw.entered for fw in rig.emulator.firmware.values()) == 0
    finally:
        rig.emulator.stop()


def test_a_socket_closed_under_the_bus_is_a_fault_of_that_bus_not_an_exception():
    import socket

    from hw_bridge.motor_bus import MotorBus

    bus = MotorBus(virtual_config().can)
    sock = socket.socket()
    fd = sock.fileno()
    sock.close()   # as udp_multicast's socket is after its bus's shutdown(): select() raised EBADF out of read()
    bus._fds = {fd: "leg_fr"}
    bus._wait(0.001)
    assert [(a.bus, a.kind) for a in bus.take_anomalies()] == [("leg_fr", "error_frame")]


def test_an_emulator_wrong_id_fault_outside_a_byte_is_refused():
    from hw_bridge.fault_injection import parse_fault

    for bad in ("300", "-1", "2.7"):   # crashed the emulator at its first reply, or truncated, until now
        with pytest.raises(ConfigError, match=r"the id expected an integer 0\.\.255"):
            parse_fault(f"wrong_id:FR_calf_joint={bad}", ("FR_calf_joint",), ("leg_fr",))
    # an OverflowError traceback, a drop in place of a 1e400 ms delay, and a =PARAM ignored, until 2026-12-25
    for bad, why in (("wrong_id:FR_calf_joint=1e400", "must be finite numbers"),
                     ("delay:FR_calf_joint=1e400", "must be finite numbers"),
                     ("drop:FR_calf_joint@1e400", "must be finite numbers"),
                     ("drop:FR_calf_joint=5", "drop takes no =PARAM"), ("busoff:leg_fr=3", "busoff takes no =PARAM")):
        with pytest.raises(ConfigError, match=why):
            parse_fault(bad, ("FR_calf_joint",), ("leg_fr",))
    assert parse_fault("delay:FR_calf_joint=5@1+2", ("FR_calf_joint",), ("leg_fr",)).param == 5.0


@pytest.mark.parametrize("attempts", [0, 101, 1_000_000_000])
def test_start_up_probes_are_bounded(attempts):
    # a billion was taken until 2026-12-25: a start-up that probed a silent motor for months
    cfg = virtual_config()
    with pytest.raises(ValueError, match=r"startup_attempts: expected 1 to 100"):
        dataclasses.replace(cfg.can, startup_attempts=attempts)
