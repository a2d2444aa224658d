"""The operator console's terminal UI (textual): keys in, requests out through a `ConsoleLink`.

Keys are read without the mouse and work over SSH. E-stop is a priority binding, so it is handled
before anything else in every state, confirmation prompts included, and it publishes from the
key handler itself. Every other key goes through one table, so a pending prompt sees each key first.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

from rich.text import Text
from textual import events
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.widgets import Static

from bus import topics
from bus.transport import Transport
from deploy.config import RunConfig
from deploy.console import view
from deploy.console.gamepad import GamepadReader
from deploy.console.link import ConsoleLink, LinkOptions
from deploy.console.twist import TwistLimits

LIN_STEP_MPS = 0.1
YAW_STEP_RADPS = 0.2
# (dvx, dvy, dwz) per key: left is +yaw and z is +vy (left), as in the base frame.
NUDGES: Mapping[str, tuple[float, float, float]] = {
    "up": (LIN_STEP_MPS, 0.0, 0.0), "down": (-LIN_STEP_MPS, 0.0, 0.0),
    "left": (0.0, 0.0, YAW_STEP_RADPS), "right": (0.0, 0.0, -YAW_STEP_RADPS),
    "z": (0.0, LIN_STEP_MPS, 0.0), "c": (0.0, -LIN_STEP_MPS, 0.0),
}
NOTE_SHOWN_S = 6.0
ESTOP_SENT_S = 0.5   # an e-stop the input thread sent this recently is not sent again by the binding
VIEWS = ("connection", "mode", "operator", "trip", "health", "twist", "events", "prompt")


class ConsoleApp(App[None]):
    """One console: shows the daemon's Status and Events and sends the operator's requests.

    `command_ranges` is the policy contract's ({"lin_vel_x": (lo, hi), ...}); None disables the twist.
    `gamepad` is an opened evdev device (see `gamepad.open_gamepad`), or None.
    """

    TITLE = "locokit console"
    CSS = """
    Screen { layout: vertical; }
    #connection, #operator, #trip, #prompt, #help { height: auto; }
    #mode { height: 3; content-align: center middle; text-style: bold; margin: 0 0 1 0; }
    #mode.mode-damp { background: red; color: white; }
    #mode.mode-walk { background: green; color: black; }
    #mode.mode-stand { background: yellow; color: black; }
    #mode.mode-idle { background: $panel; }
    #health, #twist { height: auto; margin: 1 0 0 0; }
    #events { height: 1fr; margin: 1 0 0 0; }
    #prompt { background: $boost; }
    #help { color: $text-muted; }
    """
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("space", "estop", "E-STOP", priority=True),
        Binding("ctrl+q", "quit", "quit", priority=True, show=False),
        Binding("ctrl+c", "quit", "quit", priority=True, show=False),
    ]

    def __init__(self, transport: Transport, robot_id: str, console_id: str,
                 command_ranges: Mapping[str, tuple[float, float]] | None, options: LinkOptions | None = None,
                 *, gamepad: Any | None = None, refresh_hz: float = 10.0) -> None:
        super().__init__()
        limits = TwistLimits.from_command_ranges(command_ranges) if command_ranges is not None else TwistLimits()
        options = options or LinkOptions()
        if gamepad is not None:
            options = dataclasses.replace(options, hold_to_run=True)
        self.robot_id = robot_id
        self.console_id = console_id
        self.link = ConsoleLink(transport, robot_id, console_id, limits, options)
        self.reader = GamepadReader(gamepad, self.link) if gamepad is not None else None
        self._refresh_s = 1.0 / refresh_hz
        self._status_key = topics.key(robot_id, "status")
        self._pending: tuple[str, Callable[[], None]] | None = None   # (question, what y does)
        self._note = ("", 0.0)
        self._estop_sent_at = -1e9     # when the terminal's input thread last sent an e-stop itself
        self._views: dict[str, Static] = {}
        self._keys: dict[str, Callable[[], None]] = {
            "r": self._ask_reset, "s": lambda: self._mode("stand"), "w": lambda: self._mode("walk"),
            "a": self._toggle_attack, "o": self._ask_takeover, "x": self._zero, "q": self._ask_quit,
        }
        for key, (dvx, dvy, dwz) in NUDGES.items():
            self._keys[key] = lambda dvx=dvx, dvy=dvy, dwz=dwz: self._say(self.link.nudge_target(dvx, dvy, dwz))

    def compose(self) -> ComposeResult:
        for name in VIEWS:
            yield Static(id=name)
        yield Static(view.KEYS_HELP, id="help")

    def on_mount(self) -> None:
        self._views = {name: self.query_one(f"#{name}", Static) for name in VIEWS}
        self.link.open()
        if self.reader is not None:
            self.reader.start()
        self.refresh_view()
        self.set_interval(self._refresh_s, self.refresh_view)

    def on_unmount(self) -> None:
        self.shutdown()

    def shutdown(self) -> None:
        """Stop the pad and close the link (release control, stop the heartbeat). Safe to call twice."""
        self._views = {}
        if self.reader is not None:
            self.reader.close()
        self.link.close()

    # -- keys ------------------------------------------------------------------------------------------
    def get_driver_class(self) -> type:
        """The platform's terminal driver, made to send the e-stop from its input thread.

        Measured, a key waited up to 20 ms (p99) in textual's event loop behind a screen refresh before
        its binding ran; the driver's input thread sees it first and publishes at once.
        """
        base = super().get_driver_class()
        app = self

        class EstopFirstDriver(base):  # type: ignore[misc, valid-type]
            def process_message(self, message: Any) -> None:
                if isinstance(message, events.Key) and message.key == "space":
                    app.estop_from_input_thread()
                super().process_message(message)

        return EstopFirstDriver

    def estop_from_input_thread(self) -> None:
        self.link.estop()
        self._estop_sent_at = time.monotonic()

    def action_estop(self) -> None:
        if time.monotonic() - self._estop_sent_at > ESTOP_SENT_S:  # not already sent by the input thread
            self.link.estop()  # first: nothing before the publish
        self._pending = None
        self._say("E-STOP sent: damp (latched until r reset)", force=True)
        self.refresh_view()

    def action_quit(self) -> None:  # ctrl+q / ctrl+c take the same path as q
        self._pending = None
        self._ask_quit()
        self.refresh_view()

    def on_key(self, event: events.Key) -> None:
        event.stop()
        if self._pending is not None:
            _, confirmed = self._pending
            self._pending = None
            if event.key == "y":
                confirmed()
            else:
                self._say("cancelled", force=True)
        elif (handler := self._keys.get(event.key)) is not None:
            handler()
        self.refresh_view()

    def _ask(self, question: str, confirmed: Callable[[], None]) -> None:
        self._pending = (question + "   y confirms, any other key cancels", confirmed)

    def _say(self, note: str, force: bool = False) -> None:
        """Show a note: a refusal from the link, or (force) what was done."""
        if note or force:
            self._note = (note, self.link.now())

    def _mode(self, mode: str) -> None:
        why = self.link.request_mode(mode)
        self._say(why or f"sent {mode}", force=True)

    def _ask_reset(self) -> None:
        if why := self.link.refusal():
            self._say(why)
            return
        self._ask("reset: clear the latched damp?", lambda: self._mode("reset"))

    def _toggle_attack(self) -> None:
        status = self.link.status
        if why := self.link.refusal():
            self._say(why)
        elif status is not None and status.attack_armed:
            self._say(self.link.set_attack_armed(False) or "sent disarm_attack", force=True)
        else:
            self._ask("ARM the attack?",
                      lambda: self._say(self.link.set_attack_armed(True) or "sent arm_attack", force=True))

    def _ask_takeover(self) -> None:
        role = self.link.role
        if role == "watcher":
            other = self.link.status.operator if self.link.status else "?"
            self._ask(f"take over from {other}?", lambda: self._say(self.link.claim() or "sent take_over", force=True))
        else:
            self._say(self.link.claim() or "sent claim", force=True)

    def _zero(self) -> None:
        if why := self.link.refusal():
            self._say(why)
        else:
            self.link.zero_target()

    def _ask_quit(self) -> None:
        status = self.link.status
        if self.link.role == "operator" and status is not None and status.mode in ("stand", "walk"):
            self._ask(f"quit while the robot is in {status.mode}? giving up control damps it", self.exit)
        else:
            self.exit()

    # -- display ---------------------------------------------------------------------------------------
    def refresh_view(self) -> None:
        # The widgets are held from mount on: during shutdown the timer can still fire after the
        # screen is gone, and a query would then fail.
        if not (w := self._views):
            return
        snap = self.link.snapshot()
        w["connection"].update(view.connection_line(snap, self.robot_id, self._status_key))
        label, mode = view.mode_text(snap)
        w["mode"].update(label)
        for name in ("damp", "walk", "stand", "idle"):
            w["mode"].set_class(mode == name, f"mode-{name}")
        w["operator"].update(view.operator_line(snap, self.console_id))
        w["trip"].update(view.trip_line(snap))
        w["health"].update(view.health_lines(snap))
        w["twist"].update(view.twist_lines(snap, self.link.limits.enabled))
        w["events"].update(view.events_text(snap))
        w["prompt"].update(self._prompt_text())

    def _prompt_text(self) -> Text:
        # Text, not a markup string: a note may quote an error like "[Errno 19]".
        if self._pending is not None:
            return Text(self._pending[0], style="bold yellow")
        note, at = self._note
        return Text(note if note and self.link.now() - at < NOTE_SHOWN_S else "")


def command_ranges(cfg: RunConfig) -> dict[str, tuple[float, float]] | None:
    """The twist ranges of the run config's policy contract (the daemon clamps to the same); None: no policy."""
    if cfg.policy_path is None:
        return None
    from deploy.contract import load_contract

    return dict(load_contract(cfg.policy_path, cfg.robot.joint_names, cfg.daemon.control_period_s).command_ranges)


def run_console(cfg: RunConfig, console_id: str, options: LinkOptions | None = None,
                gamepad_path: str | None = None) -> None:
    """Open the console's Zenoh session (`[bus.console]`) and the gamepad, run the UI until quit, then close."""
    from bus.zenoh_transport import ZenohTransport
    from deploy.console.gamepad import open_gamepad

    ranges = command_ranges(cfg)
    # The e-stop key is read on the terminal driver's input thread; it must not wait the default 5 ms for
    # the GIL while the UI thread renders.
    sys.setswitchinterval(0.0005)
    # Opened before the UI takes the terminal, so a wrong path is a plain error message.
    pad = open_gamepad(gamepad_path) if gamepad_path else None
    transport = ZenohTransport(cfg.bus.console)
    try:
        app = ConsoleApp(transport, cfg.robot_id, console_id, ranges, options, gamepad=pad)
        try:
            app.run()
        finally:
            app.shutdown()
    finally:
        transport.close()
