"""Faults the CAN emulator injects on request: `KIND:TARGET[=PARAM][@START[+DURATION]]`.

    drop:FR_calf_joint@5            the motor's replies are lost (it still acts on commands)
    delay:FR_calf_joint=8@5         its replies leave 8 ms late (PARAM in ms; default 10)
    duplicate:FR_calf_joint@5       each reply is sent twice (as two motors on one id would)
    corrupt:FR_calf_joint@5         its replies arrive malformed (4 of 6 bytes)
    wrong_id:FR_calf_joint@5        its replies name another id (PARAM: the id; default id + 100)
    silent:FR_calf_joint            the motor is dead: no reply, no torque (from the start: start-up refuses)
    busoff:leg_fr@5+0.5             the bus goes bus-off for 0.5 s: an error frame, then no traffic

START is seconds after the motors were enabled (the first enter-motor-mode frame); a fault without
one is active from the emulator's start. DURATION defaults to forever.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from bus.errors import ConfigError

MOTOR_FAULTS = ("drop", "delay", "duplicate", "corrupt", "wrong_id", "silent")
BUS_FAULTS = ("busoff",)
PARAM_FAULTS = ("delay", "wrong_id")
DEFAULT_DELAY_MS = 10.0
_SPEC = re.compile(r"^(?P<kind>\w+):(?P<target>[\w.-]+)(?:=(?P<param>[-+\d.eE]+))?"
                   r"(?:@(?P<start>[\d.eE+-]+?)(?:\+(?P<duration>[\d.eE]+))?)?$")


@dataclass(frozen=True, slots=True)
class InjectedFault:
    kind: str
    target: str                  # a joint (motor faults) or a bus name (busoff)
    start_s: float | None = None  # after the motors were enabled; None: from the emulator's start
    duration_s: float = math.inf
    param: float = math.nan

    def active(self, since_enabled_s: float | None) -> bool:
        if self.start_s is None:
            return since_enabled_s is None or since_enabled_s < self.duration_s
        if since_enabled_s is None:
            return False
        return self.start_s <= since_enabled_s < self.start_s + self.duration_s


def parse_fault(text: str, joints: tuple[str, ...], buses: tuple[str, ...]) -> InjectedFault:
    """One `--fault` spec; ConfigError says what was expected."""
    m = _SPEC.match(text.strip())
    if m is None:
        raise ConfigError(f"--fault {text!r}: expected KIND:TARGET[=PARAM][@START[+DURATION]], "
                          "e.g. drop:FR_calf_joint@5 or busoff:leg_fr@5+0.5")
    kind, target = m["kind"], m["target"]
    if kind not in MOTOR_FAULTS + BUS_FAULTS:
        raise ConfigError(f"--fault {text!r}: kind expected one of {list(MOTOR_FAULTS + BUS_FAULTS)}, got {kind!r}")
    names = buses if kind in BUS_FAULTS else joints
    if target not in names:
        what = "bus" if kind in BUS_FAULTS else "joint"
        raise ConfigError(f"--fault {text!r}: {what} expected one of {list(names)}, got {target!r}")
    try:
        given = {k: float(m[k]) for k in ("start", "duration", "param") if m[k] is not None}
    except ValueError:
        raise ConfigError(f"--fault {text!r}: START, DURATION and PARAM must be numbers") from None
    if not all(math.isfinite(v) for v in given.values()):
        raise ConfigError(f"--fault {text!r}: START, DURATION and PARAM must be finite numbers")
    start, duration, param = given.get("start"), given.get("duration", math.inf), given.get("param", math.nan)
    if "param" in given and kind not in PARAM_FAULTS:   # it would be ignored in silence
        raise ConfigError(f"--fault {text!r}: {kind} takes no =PARAM (only {' and '.join(PARAM_FAULTS)} do: "
                          f"the delay in ms, the reply's id)")
    if (start is not None and start < 0) or duration <= 0:
        raise ConfigError(f"--fault {text!r}: expected START >= 0 and DURATION > 0")
    if kind == "delay" and math.isnan(param):
        param = DEFAULT_DELAY_MS
    if kind == "delay" and not param > 0:
        raise ConfigError(f"--fault {text!r}: the delay expected > 0 ms, got {param}")
    if kind == "wrong_id" and not math.isnan(param) and not (param == int(param) and 0 <= param <= 255):
        # the reply's first byte: anything else crashed the emulator at the first reply
        raise ConfigError(f"--fault {text!r}: the id expected an integer 0..255, got {m['param']}")
    return InjectedFault(kind, target, start, duration, param)
