"""The MIT codec: golden vectors worked out by hand, clamping, round trips within one step, special frames."""

from __future__ import annotations

import numpy as np
import pytest

from hw_bridge.mit_codec import (
    ACTUATORS,
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO,
    FrameError,
    MitLimits,
    float_to_uint,
    lsb,
    pack_command,
    pack_reply,
    special_frame,
    unpack_command,
    unpack_reply,
)

MC, AK, DM = ACTUATORS["mini_cheetah"], ACTUATORS["ak80_9"], ACTUATORS["dm_j4310"]


def test_golden_all_zero_mini_cheetah_command():
    # p (0+12.5)*65535/25 = 32767.5, a tie, goes down -> 0x7FFF; v 65*4095/130 = 2047.5 -> 0x7FF; kp, kd 0; t 0x7FF
    assert pack_command(MC, 0, 0, 0, 0, 0) == bytes.fromhex("7FFF7FF0000007FF")


def test_golden_extremes_mini_cheetah_command():
    # p max 0xFFFF, v min 0x000, kp max 0xFFF, kd 0, t min 0x000
    assert pack_command(MC, 12.5, -65, 500, 0, -18) == bytes.fromhex("FFFF000FFF000000")


def test_golden_ak80_9_stand_command():
    # p 13.5*65535/25 = 35388.9 -> 0x8A3D; v 0x7FF; kp 20*4095/500 = 163.8 -> 0x0A4; kd 0.5*4095/5 = 409.5 -> 0x199
    assert pack_command(AK, 1.0, 0.0, 20.0, 0.5, 0.0) == bytes.fromhex("8A3D7FF0A41997FF")


def test_golden_dm_j4310_torque_command():
    # t 15*4095/20 = 3071.25 -> 0xBFF on the DM-J4310's ±10 N·m (nearest)
    assert pack_command(DM, 0, 0, 0, 0, 5.0) == bytes.fromhex("7FFF7FF000000BFF")


def test_commands_round_to_the_nearest_step_and_replies_truncate_as_the_firmware_does():
    # kp 20 at the joint through a 2:1 gear is 5 at the motor: 5*4095/500 = 40.95. Truncating gave 40 steps,
    # 19.54 at the joint (2.3 % soft, a slower trot); the nearest is 41 steps, 20.02.
    kp = unpack_command(AK, pack_command(AK, 0, 0, 5.0, 0, 0))[2]
    assert kp * 4 == pytest.approx(41 * 500 / 4095 * 4) and abs(kp * 4 - 20.0) < 0.025
    assert float_to_uint(40.95 * 500 / 4095, 0, 500, 12) == 41
    assert float_to_uint(40.95 * 500 / 4095, 0, 500, 12, nearest=False) == 40
    assert float_to_uint(0.0, -1, 1, 12) == 2047   # 2047.5: a tie goes down


def test_golden_reply():
    # id 3, p 0x7FFF, v 0x7FF, t 0x7FF -> 03 7F FF 7F F7 FF
    assert pack_reply(MC, 3, 0.0, 0.0, 0.0) == bytes.fromhex("037FFF7FF7FF")
    motor, p, v, t = unpack_reply(MC, bytes.fromhex("037FFF7FF7FF"))
    assert motor == 3
    assert abs(p) <= lsb(-12.5, 12.5, 16) and abs(v) <= lsb(-65, 65, 12) and abs(t) <= lsb(-18, 18, 12)


def test_special_frames():
    assert ENTER_MOTOR_MODE.hex().upper() == "FFFFFFFFFFFFFFFC"
    assert EXIT_MOTOR_MODE.hex().upper() == "FFFFFFFFFFFFFFFD"
    assert SET_ZERO.hex().upper() == "FFFFFFFFFFFFFFFE"
    assert special_frame(ENTER_MOTOR_MODE) == "enter_motor_mode"
    assert special_frame(pack_command(MC, 0, 0, 0, 0, 0)) is None


def test_out_of_range_values_are_clamped_not_wrapped():
    # The firmware would wrap 13 rad into a wild setpoint: the host clamps to the range first.
    assert pack_command(MC, 13.0, 100, 900, 7, 50) == pack_command(MC, 12.5, 65, 500, 5, 18)
    assert pack_command(MC, -99, -100, -1, -1, -50) == pack_command(MC, -12.5, -65, 0, 0, -18)
    assert float_to_uint(1e9, -1, 1, 12) == 4095 and float_to_uint(-1e9, -1, 1, 12) == 0


def test_a_command_never_quantises_to_a_special_frame():
    # All fields at their maximum and the torque three steps under it would be FF..FC (enter motor mode).
    t = (0xFFC + 0.5) * 36 / 4095 - 18
    frame = pack_command(MC, 12.5, 65, 500, 5, t)
    assert special_frame(frame) is None
    assert frame[:2] == bytes.fromhex("FFFE") and frame[2:] == bytes.fromhex("FFFFFFFFFFFC")


def test_non_finite_values_are_refused():
    with pytest.raises(ValueError, match="finite"):
        pack_command(MC, float("nan"), 0, 0, 0, 0)


@pytest.mark.parametrize("name", sorted(ACTUATORS))
def test_command_round_trip_within_one_step(name):
    lim = ACTUATORS[name]
    rng = np.random.default_rng(1)
    steps = (lsb(-lim.p_max, lim.p_max, 16), lsb(-lim.v_max, lim.v_max, 12), lsb(0, lim.kp_max, 12),
             lsb(0, lim.kd_max, 12), lsb(-lim.t_max, lim.t_max, 12))
    for _ in range(2000):
        x = (rng.uniform(-lim.p_max, lim.p_max), rng.uniform(-lim.v_max, lim.v_max), rng.uniform(0, lim.kp_max),
             rng.uniform(0, lim.kd_max), rng.uniform(-lim.t_max, lim.t_max))
        back = unpack_command(lim, pack_command(lim, *x))
        for value, got, step in zip(x, back, steps, strict=True):
            assert abs(value - got) <= step / 2 + 1e-9   # the nearest step


@pytest.mark.parametrize("name", sorted(ACTUATORS))
def test_reply_round_trip_within_one_step(name):
    lim = ACTUATORS[name]
    rng = np.random.default_rng(2)
    for motor_id in range(1, 13):
        p, v, t = rng.uniform(-lim.p_max, lim.p_max), rng.uniform(-lim.v_max, lim.v_max), rng.uniform(-lim.t_max,
                                                                                                           lim.t_max)
        got_id, gp, gv, gt = unpack_reply(lim, pack_reply(lim, motor_id, p, v, t))
        assert got_id == motor_id
        assert 0 <= p - gp < lsb(-lim.p_max, lim.p_max, 16) + 1e-9
        assert 0 <= v - gv < lsb(-lim.v_max, lim.v_max, 12) + 1e-9
        assert 0 <= t - gt < lsb(-lim.t_max, lim.t_max, 12) + 1e-9


def test_a_reply_with_temperatures_decodes_and_short_frames_are_refused():
    data = pack_reply(DM, 5, 1.0, 2.0, 3.0) + bytes([40, 45])   # Damiao appends MOS and rotor temperatures
    assert unpack_reply(DM, data)[0] == 5
    with pytest.raises(FrameError, match="at least 6 bytes"):
        unpack_reply(DM, data[:5])
    with pytest.raises(FrameError, match="8 bytes"):
        unpack_command(DM, bytes(7))


def test_limits_are_checked():
    with pytest.raises(ValueError, match="t_max"):
        MitLimits(p_max=12.5, v_max=30, kp_max=500, kd_max=5, t_max=0)
