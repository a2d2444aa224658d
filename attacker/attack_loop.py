"""The attack process's loop: propose from a source and publish an AttackFrame every period.

Transport and clock are passed in, so the same loop runs on Zenoh with the wall clock
(`locokit attack`) and in process with a simulated clock (tests). Deadlines are absolute
(t0 + k × period); an overrun is counted and the schedule skips ahead instead of bursting. The
source's time is the schedule's, k × period, so a seeded run proposes the same sequence however
late its ticks were. On the way out (duration, stop, Ctrl-C) one last frame with `armed = False`
and zeros tells the daemon the sender is done, so it ramps to zero now rather than at expiry.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from attacker.envelope import AttackVector
from attacker.observation import AttackObservation, observation_from_bus
from attacker.sources import AttackSource
from bus import topics
from bus.messages import AttackFrame, SensorFrame, StateEstimate, Status
from bus.transport import Transport

log = logging.getLogger("locokit.attack")
_WARN_EVERY = 50   # missed-deadline warnings: the first, then every 50th


class LoopClock(Protocol):
    """What the loop needs of a clock (deploy.clock's SimClock and WallClock are ones)."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> float: ...   # returns the lateness, s


@dataclass(frozen=True, slots=True)
class AttackRunReport:
    source: str
    frames: int                     # armed frames published
    missed: int                     # periods skipped because a tick came too late
    observed: int                   # proposals made with an observation (sources that observe)
    duration_s: float               # clock time from the first frame to the last
    stopped: Literal["duration", "stop", "interrupt"]

    def as_dict(self) -> dict[str, object]:
        return {"source": self.source, "frames": self.frames, "missed": self.missed, "observed": self.observed,
                "duration_s": self.duration_s, "stopped": self.stopped}


def frame_of(vec: AttackVector, *, t: float, tick: int, armed: bool) -> AttackFrame:
    return AttackFrame(t=t, tick=tick, armed=armed, command=vec.command, orientation_error=vec.orientation_error,
                       base_force=vec.base_force, foot_forces=vec.foot_forces)


class _Observer:
    """The newest estimate, sensor frame and daemon status on the bus, as an AttackObservation.

    The command observed is the one the daemon follows, from its status: a twist on the `twist` topic
    may be one the daemon ignores (not its operator's), and `run --twist` is on no topic at all."""

    def __init__(self, transport: Transport, robot_id: str) -> None:
        self._state = transport.subscribe(topics.key(robot_id, "state"), StateEstimate, "latest")
        self._sensors = transport.subscribe(topics.key(robot_id, "sensors"), SensorFrame, "latest")
        self._status = transport.subscribe(topics.key(robot_id, "status"), Status, "latest")

    def latest(self) -> AttackObservation | None:
        state, frame, status = self._state.latest(), self._sensors.latest(), self._status.latest()
        if state is None or frame is None or status is None or not np.isfinite(status.twist).all():
            return None   # nothing heard yet: the source decides what an unobserved tick proposes
        return observation_from_bus(state, frame, status.twist)


def run_attack_loop(source: AttackSource, transport: Transport, clock: LoopClock, *, robot_id: str, rate_hz: float,
                    rng: np.random.Generator, duration_s: float | None = None, scale: float = 1.0,
                    stop: threading.Event | None = None) -> AttackRunReport:
    """Publish `source`'s proposals × `scale` on locokit/<robot_id>/attack every 1/rate_hz s.

    Runs until `duration_s` of schedule has been covered (frames at 0, 1/rate_hz, ... < duration_s),
    `stop` is set, or KeyboardInterrupt (Ctrl-C, SIGTERM through the CLI), which ends it cleanly.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz: expected > 0, got {rate_hz}")
    if duration_s is not None and not duration_s >= 0:
        raise ValueError(f"duration_s: expected >= 0 s, got {duration_s}")
    period = 1.0 / rate_hz
    key = topics.key(robot_id, "attack")
    observer = _Observer(transport, robot_id) if source.observes else None
    source.reset(rng)
    frames = missed = observed = k = 0
    stopped: Literal["duration", "stop", "interrupt"] = "duration"
    t0 = clock.now()
    try:
        while True:
            if stop is not None and stop.is_set():
                stopped = "stop"
                break
            if duration_s is not None and k * period >= duration_s - 1e-9:
                break
            late = clock.sleep_until(t0 + k * period)
            if late >= period:   # skip the periods already gone; never burst to catch up
                skipped = int(late // period)
                missed += skipped
                k += skipped
                if missed == skipped or missed // _WARN_EVERY != (missed - skipped) // _WARN_EVERY:
                    log.warning("attack %s: %d missed deadlines so far (%.1f ms late)", source.name, missed,
                                late * 1e3)
                continue   # re-check the duration before proposing at the new tick
            obs = observer.latest() if observer is not None else None
            observed += obs is not None
            vec = source.propose(k * period, obs)
            if scale != 1.0:
                vec = AttackVector.from_flat(vec.flat() * scale)
            transport.publish(key, frame_of(vec, t=clock.now(), tick=k, armed=True))
            frames += 1
            k += 1
    except KeyboardInterrupt:
        stopped = "interrupt"
    finally:
        transport.publish(key, frame_of(AttackVector(), t=clock.now(), tick=k, armed=False))
    return AttackRunReport(source=source.name, frames=frames, missed=missed, observed=observed,
                           duration_s=clock.now() - t0, stopped=stopped)
