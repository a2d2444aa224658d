"""An optional gamepad (Linux evdev) as the hold-to-run device: pure logic, plus the thread that reads the pad.

A terminal cannot see a key being released, so the pad's dead-man button is what "hold to run" means:
it must be held for the twist to be non-zero and for a walk request, and releasing it while the robot
walks sends an e-stop. A pad that stops answering (unplugged: a read error) sends an e-stop too.
`evdev` is imported only when a pad is used.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from bus.errors import ConfigError
from deploy.console.link import ConsoleLink
from deploy.console.twist import ZERO, Twist, TwistLimits, clamp

log = logging.getLogger("locokit.console")

# Linux input event codes (linux/input-event-codes.h), so the logic needs no evdev to be tested.
EV_KEY, EV_ABS = 1, 3
BTN_SOUTH, BTN_EAST, BTN_NORTH, BTN_WEST, BTN_TL, BTN_TR = 0x130, 0x131, 0x133, 0x134, 0x136, 0x137
ABS_X, ABS_Y, ABS_RX, ABS_RY = 0x00, 0x01, 0x03, 0x04
# Key values: 0 release, 1 press, 2 autorepeat.
KEY_UP, KEY_DOWN = 0, 1
DEFAULT_AXIS_RANGE = (-32768, 32767)  # an Xbox-style stick, when the device does not say


class InputEventLike(Protocol):
    """What `evdev.InputEvent` has and the logic reads."""

    type: int
    code: int
    value: int


@dataclass(frozen=True, slots=True)
class PadMapping:
    """Which button and axis does what. Axes are read with up and left negative (evdev's convention)."""

    deadman: int = BTN_TR      # right shoulder: hold to run
    estop: int = BTN_EAST      # B / circle
    stand: int = BTN_SOUTH     # A / cross
    walk: int = BTN_NORTH      # Y / triangle (only with the dead-man held)
    vx_axis: int = ABS_Y       # left stick up = forward
    vy_axis: int = ABS_X       # left stick left = +vy (left)
    wz_axis: int = ABS_RX      # right stick left = +wz (turn left)
    deadzone: float = 0.1      # of the stick's half range

    def __post_init__(self) -> None:
        if not 0.0 <= self.deadzone < 1.0:
            raise ConfigError(f"gamepad deadzone: expected 0 <= deadzone < 1, got {self.deadzone}")


@dataclass(frozen=True, slots=True)
class PadCommand:
    """What the pad asks the console to do; `twist` only for action="target"."""

    action: Literal["estop", "stand", "walk", "target"]
    reason: str = ""
    twist: Twist = field(default=ZERO)


def stick_to_unit(raw: int, lo: int, hi: int, deadzone: float) -> float:
    """A raw axis value as -1..1 (centre 0), with the deadzone removed and the rest rescaled to stay continuous."""
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    if half <= 0 or not math.isfinite(raw):   # evdev gives integers; anything else is no stick position
        return 0.0
    x = max(-1.0, min(1.0, (raw - centre) / half))
    if abs(x) <= deadzone:
        return 0.0
    return (abs(x) - deadzone) / (1.0 - deadzone) * (1.0 if x > 0 else -1.0)


def _scale(unit: float, bounds: tuple[float, float]) -> float:
    # Each side of the stick spans its own side of the range, so an asymmetric range (-0.5..1.0) is
    # reached fully both ways.
    return unit * bounds[1] if unit >= 0 else -unit * bounds[0]


class GamepadLogic:
    """The pad's state and what each event means. Pure: events and times in, commands out."""

    def __init__(self, limits: TwistLimits, mapping: PadMapping | None = None,
                 axis_ranges: Mapping[int, tuple[int, int]] | None = None) -> None:
        self.limits = limits
        self.mapping = mapping or PadMapping()
        self.axis_ranges = dict(axis_ranges or {})
        self.deadman_held = False
        self.lost = False
        self.last_event_s: float | None = None
        self._unit = {"vx": 0.0, "vy": 0.0, "wz": 0.0}

    @property
    def target(self) -> Twist:
        """The sticks' twist, clamped to the limits; zero unless the dead-man is held and the pad is there."""
        if not self.deadman_held or self.lost:
            return ZERO
        # Up and left are negative on the axes; forward, left and turn-left are positive in the twist.
        u = self._unit
        raw = Twist(_scale(-u["vx"], self.limits.vx), _scale(-u["vy"], self.limits.vy),
                    _scale(-u["wz"], self.limits.wz))
        return clamp(raw, self.limits)

    def feed(self, event: InputEventLike, now: float, mode: str | None) -> list[PadCommand]:
        """One input event at local time `now`; `mode` is the robot's mode when this console is the
        operator, else None (a watcher's dead-man means nothing)."""
        self.last_event_s = now
        m = self.mapping
        if self.lost:
            return []
        if event.type == EV_KEY and event.value in (KEY_UP, KEY_DOWN):
            pressed = event.value == KEY_DOWN
            if event.code == m.estop and pressed:
                return [PadCommand("estop", "gamepad e-stop button")]
            if event.code == m.deadman:
                was_held, self.deadman_held = self.deadman_held, pressed
                out = [PadCommand("target", twist=self.target)]
                if was_held and not pressed and mode == "walk":
                    out.insert(0, PadCommand("estop", "gamepad dead-man released while walking"))
                return out
            if event.code == m.stand and pressed:
                return [PadCommand("stand", "gamepad")]
            if event.code == m.walk and pressed and self.deadman_held:
                return [PadCommand("walk", "gamepad")]
            return []
        if event.type == EV_ABS:
            axis = {m.vx_axis: "vx", m.vy_axis: "vy", m.wz_axis: "wz"}.get(event.code)
            if axis is None:
                return []
            lo, hi = self.axis_ranges.get(event.code, DEFAULT_AXIS_RANGE)
            self._unit[axis] = stick_to_unit(event.value, lo, hi, m.deadzone)
            return [PadCommand("target", twist=self.target)] if self.deadman_held else []
        return []

    def unplugged(self, now: float, reason: str) -> list[PadCommand]:
        """The pad stopped answering: e-stop, and nothing from it counts any more."""
        self.last_event_s = now
        self.lost, self.deadman_held = True, False
        return [PadCommand("estop", f"gamepad lost: {reason}")]


# -- the device side --------------------------------------------------------------------------------------
def import_evdev() -> Any:
    try:
        import evdev
    except ImportError as exc:
        raise ConfigError(f"--gamepad: needs the evdev package (pip install evdev==2.0.0): {exc}") from None
    return evdev


def find_gamepad(mapping: PadMapping | None = None) -> str:
    """The first input device with the mapping's e-stop and dead-man buttons (`--gamepad auto`)."""
    evdev, mapping = import_evdev(), mapping or PadMapping()
    seen = []
    for path in evdev.list_devices():
        try:
            dev = evdev.InputDevice(path)
        except OSError:
            continue
        keys = dev.capabilities().get(EV_KEY, [])
        seen.append(f"{path} ({dev.name})")
        dev.close()
        if mapping.estop in keys and mapping.deadman in keys:
            return path
    raise ConfigError("--gamepad auto: expected an input device with BTN_EAST and BTN_TR, "
                      f"found {seen or 'no readable /dev/input/event* devices'}")


def open_gamepad(path: str, mapping: PadMapping | None = None) -> Any:
    """Open the pad (`auto`: the first that looks like one) before the UI starts, so a bad path is a clean error."""
    evdev = import_evdev()
    path = find_gamepad(mapping) if path == "auto" else path
    try:
        return evdev.InputDevice(path)
    except OSError as exc:
        raise ConfigError(f"--gamepad {path}: cannot open the device ({exc})") from None


def axis_ranges(device: Any, mapping: PadMapping) -> dict[int, tuple[int, int]]:
    ranges = {}
    for code in (mapping.vx_axis, mapping.vy_axis, mapping.wz_axis):
        try:
            info = device.absinfo(code)
        except (OSError, KeyError, TypeError):
            continue
        ranges[code] = (info.min, info.max)
    return ranges


class GamepadReader:
    """Reads an opened evdev device on its own thread and applies the logic's commands to the link."""

    def __init__(self, device: Any, link: ConsoleLink, mapping: PadMapping | None = None) -> None:
        self.device = device
        self.link = link
        mapping = mapping or PadMapping()
        self.logic = GamepadLogic(link.limits, mapping, axis_ranges(device, mapping))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="console-gamepad", daemon=True)

    def start(self) -> None:
        self.link.set_pad_note(f"gamepad {getattr(self.device, 'name', '')}: hold the dead-man to run")
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
        with contextlib.suppress(OSError):  # already gone when unplugged
            self.device.close()

    def _loop(self) -> None:
        clock = self.link.now
        while not self._stop.is_set():
            try:
                # select with a timeout, so close() is noticed; read() returns what is queued.
                ready, _, _ = select.select([self.device.fd], [], [], 0.1)
                events = list(self.device.read()) if ready else []
            except BlockingIOError:
                continue
            except OSError as exc:  # ENODEV when unplugged
                self.apply(self.logic.unplugged(clock(), str(exc)))
                log.warning("gamepad lost: %s", exc)
                return
            for event in events:
                self.apply(self.logic.feed(event, clock(), self._operator_mode()))

    def _operator_mode(self) -> str | None:
        status = self.link.status
        return status.mode if status is not None and self.link.role == "operator" else None

    def apply(self, commands: list[PadCommand]) -> None:
        for cmd in commands:
            if cmd.action == "estop":
                self.link.estop()
                self.link.set_deadman(self.logic.deadman_held)
                self.link.set_pad_note(cmd.reason)
            elif cmd.action == "target":
                self.link.set_deadman(self.logic.deadman_held)
                self.link.set_target(cmd.twist)
            else:
                self.link.request_mode(cmd.action)
