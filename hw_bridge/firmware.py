"""The MIT firmware of one emulated actuator: modes, setpoint, timeout, zeroing and its replies.

As Ben Katz's mini cheetah firmware behaves: every frame is answered with the motor's state from
before the frame; `FF..FC` enters motor mode, `FF..FD` leaves it, `FF..FE` makes the present
position the encoder's zero; a command is taken only in motor mode; with no frame for
`timeout_s` the gains and feed-forward drop to zero (limp) until the next command. Pure state,
no I/O: the emulator owns the clock and the bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hw_bridge.mit_codec import COMMAND_BYTES, MitLimits, pack_reply, special_frame, unpack_command

Setpoint = tuple[float, float, float, float, float]   # p, v, kp, kd, t in the motor's units
LIMP: Setpoint = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class MotorFirmware:
    can_id: int
    limits: MitLimits
    timeout_s: float
    motor_mode: bool = False
    setpoint: Setpoint = LIMP
    last_rx: float = -math.inf
    zero_shift: float = 0.0        # motor-side position of the encoder's zero (SET_ZERO moves it)
    commands: int = 0
    ignored: int = 0               # frames that were neither a command of 8 bytes nor a special frame
    entered: int = 0               # enter-motor-mode frames taken
    timeouts: int = 0
    _timed_out: bool = field(default=False, repr=False)

    def receive(self, data: bytes, now: float, p: float, v: float, t: float) -> bytes:
        """Take one frame at `now`; returns the reply: the state (p, v, t at the shaft) from before it."""
        reply = pack_reply(self.limits, self.can_id, p - self.zero_shift, v, t)
        self.last_rx = now
        self._timed_out = False
        kind = special_frame(data)
        if kind == "enter_motor_mode":
            self.motor_mode = True
            self.entered += 1
            self.setpoint = LIMP
        elif kind == "exit_motor_mode":
            self.motor_mode = False
            self.setpoint = LIMP
        elif kind == "set_zero":
            self.zero_shift = p
        elif len(data) == COMMAND_BYTES:
            if self.motor_mode:
                self.setpoint = unpack_command(self.limits, data)
                self.commands += 1
        else:
            self.ignored += 1
        return reply

    def effective(self, now: float) -> Setpoint:
        """The setpoint the motor acts on at `now`, at the shaft (zero shift undone): limp when not in motor
        mode or timed out."""
        if not self.motor_mode:
            return LIMP
        if now - self.last_rx > self.timeout_s:
            if not self._timed_out:
                self._timed_out = True
                self.timeouts += 1
            return LIMP
        p, v, kp, kd, t = self.setpoint
        return (p + self.zero_shift, v, kp, kd, t)
