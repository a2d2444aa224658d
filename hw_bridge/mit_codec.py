"""The MIT mini cheetah CAN protocol: pure packing and unpacking of command and reply frames.

Command (host -> motor, standard ID = the motor's CAN ID, 8 bytes), big-endian bit fields:
    p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8] kp[7:0] kd[11:4] kd[3:0]|t[11:8] t[7:0]
Reply (motor -> host, 6 bytes; some firmwares append temperatures, ignored here):
    id p[15:8] p[7:0] v[11:4] v[3:0]|t[11:8] t[7:0]

A value x maps to an unsigned integer near (x - min) * (2^bits - 1) / (max - min): the host rounds
its commands to the nearest step (a tie goes down, so the all-zero command is the familiar
7F FF 7F F0 00 00 07 FF); the firmware truncates its replies. Truncating commands would lower
every gain by up to one step: with a 2:1 gear (gains / 4 at the motor) kp 20 became 19.54,
which slows the trot measurably (docs/hardware.md). The
firmware does not clamp: an out-of-range value wraps around into a wild setpoint, so every
field is clamped to the actuator's range here, before quantising. Values are in the motor's
own units (rad, rad/s, N·m at its output shaft); joint-space conversion is hw_bridge.bridge's.

Nothing here does I/O, keeps state or reads a clock (STYLE.md rule 8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

COMMAND_BYTES = 8
REPLY_BYTES = 6
ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
SET_ZERO = bytes([0xFF] * 7 + [0xFE])
SPECIAL_FRAMES = {ENTER_MOTOR_MODE: "enter_motor_mode", EXIT_MOTOR_MODE: "exit_motor_mode", SET_ZERO: "set_zero"}

P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12


class FrameError(ValueError):
    """A CAN payload that is not a valid MIT frame (wrong length); the motor bus counts and drops it."""


@dataclass(frozen=True, slots=True)
class MitLimits:
    """One actuator model's field ranges: position ±p_max rad, velocity ±v_max rad/s, kp 0..kp_max
    N·m/rad, kd 0..kd_max N·m·s/rad, torque ±t_max N·m (all at the actuator's output shaft)."""

    p_max: float
    v_max: float
    kp_max: float
    kd_max: float
    t_max: float

    def __post_init__(self) -> None:
        for name in ("p_max", "v_max", "kp_max", "kd_max", "t_max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                                and value > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")


# The models the kit knows; a config may name one or declare its own ranges (hw_bridge/config.py).
ACTUATORS: dict[str, MitLimits] = {
    "mini_cheetah": MitLimits(p_max=12.5, v_max=65.0, kp_max=500.0, kd_max=5.0, t_max=18.0),
    "ak80_9": MitLimits(p_max=12.5, v_max=50.0, kp_max=500.0, kd_max=5.0, t_max=18.0),
    "dm_j4310": MitLimits(p_max=12.5, v_max=30.0, kp_max=500.0, kd_max=5.0, t_max=10.0),
}


def float_to_uint(x: float, x_min: float, x_max: float, bits: int, *, nearest: bool = True) -> int:
    """Quantise `x`, clamped to [x_min, x_max], to `bits` bits as the firmware decodes it.

    nearest (the host's commands): the nearest step, a tie going down; else truncated, as the
    firmware's own float_to_uint encodes its replies.
    """
    if not math.isfinite(x):
        raise ValueError(f"float_to_uint: expected a finite value, got {x!r}")
    span = x_max - x_min
    x = min(max(x, x_min), x_max)
    scaled = (x - x_min) * ((1 << bits) - 1) / span
    return min(max(math.ceil(scaled - 0.5), 0) if nearest else int(scaled), (1 << bits) - 1)


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    return u * (x_max - x_min) / ((1 << bits) - 1) + x_min


def lsb(x_min: float, x_max: float, bits: int) -> float:
    """One quantisation step of a field, in its unit."""
    return (x_max - x_min) / ((1 << bits) - 1)


def pack_command(limits: MitLimits, p: float, v: float, kp: float, kd: float, t: float) -> bytes:
    """The 8-byte MIT command, every field clamped to `limits` first. Raises ValueError for a non-finite value.

    A command that would quantise to one of the special frames (all fields at their maximum) has its
    position lowered by one step, so that it can never enter, leave motor mode or zero the encoder.
    """
    lim = limits
    p_i = float_to_uint(p, -lim.p_max, lim.p_max, P_BITS)
    v_i = float_to_uint(v, -lim.v_max, lim.v_max, V_BITS)
    kp_i = float_to_uint(kp, 0.0, lim.kp_max, KP_BITS)
    kd_i = float_to_uint(kd, 0.0, lim.kd_max, KD_BITS)
    t_i = float_to_uint(t, -lim.t_max, lim.t_max, T_BITS)
    frame = _pack(p_i, v_i, kp_i, kd_i, t_i)
    if frame in SPECIAL_FRAMES:
        frame = _pack(p_i - 1, v_i, kp_i, kd_i, t_i)
    return frame


def _pack(p_i: int, v_i: int, kp_i: int, kd_i: int, t_i: int) -> bytes:
    return bytes((
        p_i >> 8, p_i & 0xFF,
        v_i >> 4, ((v_i & 0xF) << 4) | (kp_i >> 8),
        kp_i & 0xFF,
        kd_i >> 4, ((kd_i & 0xF) << 4) | (t_i >> 8),
        t_i & 0xFF,
    ))


def unpack_command(limits: MitLimits, data: bytes) -> tuple[float, float, float, float, float]:
    """(p, v, kp, kd, t) of an 8-byte command, as the firmware reads it. Raises FrameError."""
    if len(data) != COMMAND_BYTES:
        raise FrameError(f"MIT command: expected {COMMAND_BYTES} bytes, got {len(data)}")
    lim = limits
    p_i = (data[0] << 8) | data[1]
    v_i = (data[2] << 4) | (data[3] >> 4)
    kp_i = ((data[3] & 0xF) << 8) | data[4]
    kd_i = (data[5] << 4) | (data[6] >> 4)
    t_i = ((data[6] & 0xF) << 8) | data[7]
    return (uint_to_float(p_i, -lim.p_max, lim.p_max, P_BITS), uint_to_float(v_i, -lim.v_max, lim.v_max, V_BITS),
            uint_to_float(kp_i, 0.0, lim.kp_max, KP_BITS), uint_to_float(kd_i, 0.0, lim.kd_max, KD_BITS),
            uint_to_float(t_i, -lim.t_max, lim.t_max, T_BITS))


def pack_reply(limits: MitLimits, motor_id: int, p: float, v: float, t: float) -> bytes:
    """The 6-byte reply a motor sends: its id byte, then position, velocity, torque (clamped, truncated as
    the firmware does)."""
    if not 0 <= motor_id <= 0xFF:
        raise ValueError(f"motor_id: expected 0..255 (one byte), got {motor_id}")
    lim = limits
    p_i = float_to_uint(p, -lim.p_max, lim.p_max, P_BITS, nearest=False)
    v_i = float_to_uint(v, -lim.v_max, lim.v_max, V_BITS, nearest=False)
    t_i = float_to_uint(t, -lim.t_max, lim.t_max, T_BITS, nearest=False)
    return bytes((motor_id, p_i >> 8, p_i & 0xFF, v_i >> 4, ((v_i & 0xF) << 4) | (t_i >> 8), t_i & 0xFF))


def reply_motor_id(data: bytes) -> int:
    """The motor id byte of a reply. Raises FrameError for a payload too short to be one."""
    if len(data) < REPLY_BYTES:
        raise FrameError(f"MIT reply: expected at least {REPLY_BYTES} bytes, got {len(data)}")
    return data[0]


def unpack_reply(limits: MitLimits, data: bytes) -> tuple[int, float, float, float]:
    """(motor_id, p, v, t) of a reply. Raises FrameError. Bytes past the sixth (temperatures) are ignored."""
    motor_id = reply_motor_id(data)
    lim = limits
    p_i = (data[1] << 8) | data[2]
    v_i = (data[3] << 4) | (data[4] >> 4)
    t_i = ((data[4] & 0xF) << 8) | data[5]
    return (motor_id, uint_to_float(p_i, -lim.p_max, lim.p_max, P_BITS),
            uint_to_float(v_i, -lim.v_max, lim.v_max, V_BITS), uint_to_float(t_i, -lim.t_max, lim.t_max, T_BITS))


def special_frame(data: bytes) -> str | None:
    """'enter_motor_mode', 'exit_motor_mode', 'set_zero', or None for any other payload."""
    return SPECIAL_FRAMES.get(bytes(data))
