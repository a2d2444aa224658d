"""The clock seam: simulated time (lockstep, jumps to the deadline) or the wall clock.

Both advance to absolute deadlines and call their listeners with the new time, so the
lockstep physics and a real-time inline bridge are driven by the same loop code.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

Listener = Callable[[float], None]


class Clock(Protocol):
    def now(self) -> float:
        """Seconds, float64, since the clock started."""

    def sleep_until(self, t: float) -> float:
        """Wait until `t`; returns the lateness in seconds (>= 0)."""

    def on_advance(self, listener: Listener) -> None:
        """Call `listener(now)` every time the clock has advanced."""

    def wait_until(self, t: float, wake: threading.Event) -> bool:
        """Like `sleep_until`, but return True early (without advancing) if `wake` is set first."""


class SimClock:
    """Simulated time: `sleep_until` jumps to the deadline after its listeners caught up."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._listeners: list[Listener] = []

    def now(self) -> float:
        return self._t

    def on_advance(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def sleep_until(self, t: float) -> float:
        if t > self._t:
            for listener in self._listeners:
                listener(t)
            self._t = float(t)
        return 0.0

    def wait_until(self, t: float, wake: threading.Event) -> bool:
        # Simulated time has no "meanwhile": whatever was sent arrived before this tick.
        self.sleep_until(t)
        return False


class WallClock:
    """The monotonic wall clock; sleeps coarsely, then spins the last stretch for precision."""

    def __init__(self, spin_s: float = 0.0008) -> None:
        self._origin = time.monotonic()
        self._spin_s = spin_s
        self._listeners: list[Listener] = []

    def now(self) -> float:
        return time.monotonic() - self._origin

    def on_advance(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def sleep_until(self, t: float) -> float:
        remaining = t - self.now()
        if remaining > self._spin_s:
            time.sleep(remaining - self._spin_s)
        while self.now() < t:
            pass
        now = self.now()
        for listener in self._listeners:
            listener(now)
        return max(0.0, now - t)

    def wait_until(self, t: float, wake: threading.Event) -> bool:
        remaining = t - self.now()
        if remaining > self._spin_s and wake.wait(remaining - self._spin_s):
            return True
        while self.now() < t:
            if wake.is_set():
                return True
        self.sleep_until(t)  # now due: runs the listeners
        return False


CLOCKS = {"sim": "deploy.clock:SimClock", "wall": "deploy.clock:WallClock"}
