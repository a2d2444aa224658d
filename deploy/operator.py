"""One operator at a time: which console is in charge, and how fresh its heartbeat is.

Pure bookkeeping, like the mode machine. Until a console claims control, commands from any
sender are accepted (scripts, tests, lockstep campaigns). Once one has, only that console's
mode, twist and arming requests count; an e-stop (`damp`) is accepted from anyone, always.
A second console takes over only explicitly (`take_over`; `claim` is refused while another
console is in charge), and every change is an event.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

# Each console's heartbeat seq goes up by one. Going back this often within the window is not one console
# restarting but two sending under one id: neither then has the dead-man it thinks it has.
SHARED_ID_REWINDS, SHARED_ID_WINDOW_S = 3, 2.0


@dataclass(frozen=True, slots=True)
class Decision:
    accepted: bool
    rule: str         # the Event rule: claim, takeover, release, arm_attack, disarm_attack, or what was refused
    detail: str


class OperatorGate:
    def __init__(self) -> None:
        self.operator = ""
        self._since: float | None = None           # when the operator claimed (its heartbeat age starts there)
        self._heard: dict[str, float] = {}         # console id -> our clock when its last heartbeat arrived
        self._seq: dict[str, int] = {}             # console id -> its last heartbeat's seq
        self._rewinds: dict[str, deque[float]] = {}   # console id -> when its seq went back, the newest few

    def heard(self, source: str, t: float, seq: int | None = None) -> None:
        """A heartbeat from `source` (its `seq`) arrived at `t` (on the daemon's clock)."""
        self._heard[source] = t
        if seq is not None:
            last = self._seq.get(source)
            if last is not None and seq < last:   # a repeat is not a rewind (a sender that does not count)
                self._rewinds.setdefault(source, deque(maxlen=SHARED_ID_REWINDS)).append(t)
            self._seq[source] = seq

    def shared_operator_id(self, t: float) -> str:
        """Why the operator's id seems to be sent by two consoles ('' when it does not)."""
        rewinds = self._rewinds.get(self.operator) if self.operator else None
        if rewinds is None or len(rewinds) < SHARED_ID_REWINDS or t - rewinds[0] > SHARED_ID_WINDOW_S:
            return ""
        return (f"two consoles send heartbeats as {self.operator!r} (its seq went back {SHARED_ID_REWINDS} times in "
                f"{t - rewinds[0]:.1f} s): each console needs its own --id")

    def heartbeat_age(self, t: float) -> float | None:
        """Seconds since the operator's last heartbeat (or its claim, if none since); None: no operator."""
        if not self.operator:
            return None
        last = max(self._heard.get(self.operator, -1e300), self._since if self._since is not None else -1e300)
        return t - last

    def accepts(self, source: str) -> bool:
        return not self.operator or source == self.operator

    def request(self, action: str, source: str, t: float) -> Decision:
        """claim, take_over, release, arm_attack or disarm_attack from console `source` at time `t`."""
        if action in ("claim", "take_over", "release") and not source:
            return Decision(False, "operator", f"{action}: a console must say who it is (empty source)")
        if action in ("claim", "take_over"):
            if source == self.operator:
                return Decision(False, "operator", f"{action}: {source!r} is already the operator")
            if action == "claim" and self.operator:
                # Two consoles starting together both claim a free robot: the second must not take it silently.
                return Decision(False, "operator", f"claim from {source!r}: {self.operator!r} is the operator "
                                "(take_over replaces it)")
            previous, self.operator, self._since = self.operator, source, t
            if previous:
                return Decision(True, "takeover", f"{source!r} took over from {previous!r}")
            return Decision(True, "claim", f"{source!r} is the operator")
        if not self.accepts(source) or (action == "release" and not self.operator):
            who = repr(self.operator) if self.operator else "no console"
            return Decision(False, "operator", f"{action} from {source!r}: {who} is the operator")
        if action == "release":
            self.operator, self._since = "", None
            return Decision(True, "release", f"{source!r} released control")
        return Decision(True, action, f"by {source or 'unknown'!r}")
