"""A CAN bus on a simulated clock, for CanBridge's reply rules: each motor answers every frame `rtt_s` (plus a
seeded jitter) after it is sent, plus a delay from a chosen time on; replies are stamped on arrival, as python-can's
interfaces stamp them. Time passes only while the bridge waits on it, so a run is exact and repeatable, which the
wall-clock rig (tests/hw_bridge/rig.py) cannot be: there, where a late reply lands depends on the host."""

from __future__ import annotations

import heapq
import math

import numpy as np

from bus.messages import JointCommand
from hw_bridge.imu_source import ManualImu
from hw_bridge.motor_bus import Reply
from tests.hw_bridge.rig import make_bridge, virtual_config


class SimClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class TimedBus:
    """Stands in for CanBridge.bus (a MotorBus): the same calls, on `clock`."""

    def __init__(self, can_cfg, clock: SimClock, motor_p: dict[str, float], rtt_s: float = 0.0004,
                 seed: int = 0) -> None:
        self.clock, self.rtt_s, self.motor_p = clock, rtt_s, motor_p
        self.joints = tuple(can_cfg.motors)
        self.replies: dict[str, list[Reply]] = {j: [] for j in self.joints}
        self._due: list[tuple[float, int, str]] = []   # (arrival, sequence, joint)
        self._seq = 0
        self._rng = np.random.default_rng(seed)
        self.delays: dict[str, tuple[float, float]] = {}   # joint -> (from, delay s)
        self._frames_to: dict[str, int] = {}                 # frames sent to each motor
        self._lost: set[tuple[str, int]] = set()

    def lose(self, joint: str, nth: int) -> None:
        """The reply to the `nth` frame sent to `joint` from now on (1: the next) is lost."""
        self._lost.add((joint, self._frames_to.get(joint, 0) + nth))

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def send(self, frames) -> float:
        for j in frames:
            self.clock.t += 15e-6   # the host's cost per frame
            self._frames_to[j] = self._frames_to.get(j, 0) + 1
            if (j, self._frames_to[j]) in self._lost:
                continue
            since, delay = self.delays.get(j, (math.inf, 0.0))
            late = delay if self.clock.t >= since else 0.0
            arrival = self.clock.t + self.rtt_s * (1.0 + self._rng.uniform()) + late
            heapq.heappush(self._due, (arrival, self._seq, j))
            self._seq += 1
        return self.clock.t

    def _deliver(self, owed: dict[str, int]) -> None:
        while self._due and self._due[0][0] <= self.clock.t:
            arrival, _, j = heapq.heappop(self._due)
            self.replies[j].append(Reply(self.motor_p[j], 0.0, 0.0, arrival))
            if j in owed:
                owed[j] -= 1
                if owed[j] <= 0:
                    del owed[j]

    def receive(self, deadline: float, waiting=(), counts=None) -> None:
        wanted = dict.fromkeys(waiting, 1) if counts is None else counts
        owed = {j: n - len(self.replies[j]) for j, n in wanted.items() if n > len(self.replies[j])}
        while True:
            self._deliver(owed)
            if not owed or self.clock.t >= deadline:
                return
            nxt = self._due[0][0] if self._due else math.inf
            self.clock.t = min(max(nxt, self.clock.t), deadline)

    def drain(self) -> None:
        self._deliver({})

    def take_replies(self) -> dict[str, list[Reply]]:
        out, self.replies = self.replies, {j: [] for j in self.joints}
        return out

    def take_anomalies(self) -> list:
        return []


class TimedRun:
    """A CanBridge on a TimedBus, driven as the daemon drives it: with `poll_lead_s` > 0 the poll goes out that long
    before each tick and is read at once (sensing ahead), else the tick reads; the command follows ~2 ms into the
    tick. `ticks(n)` returns each read's bridge_fault."""

    PERIOD = 0.02

    def __init__(self, poll_lead_s: float, reply_timeout_s: float, seed: int = 0) -> None:
        cfg = virtual_config(poll_lead_s=poll_lead_s, reply_timeout_s=reply_timeout_s)
        self.cfg, self.lead = cfg, poll_lead_s
        self.clock = SimClock()
        self.imu = ManualImu(self.clock)
        self.bridge = make_bridge(cfg, self.imu, clock=self.clock, imu_wait_s=0.0)
        names = cfg.robot.joint_names
        self.q0 = np.array([cfg.robot.default_joint_angles[j] for j in names])
        motors = cfg.can.motors
        p = {j: (q - motors[j].zero_offset_rad) * motors[j].gear_ratio * motors[j].direction
             for j, q in zip(names, self.q0, strict=True)}   # every motor at the default pose
        self.bus = TimedBus(cfg.can, self.clock, p, seed=seed)
        self.bridge.bus = self.bus
        self._rng = np.random.default_rng(seed + 1)
        self._put_imu()
        self.bridge.open()
        self.bridge.activate()
        self.t0 = math.ceil(self.clock.t) + 1.0
        self.k = 0

    def _put_imu(self) -> None:
        self.imu.put([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 9.81])

    def tick_time(self, k: int) -> float:
        return self.t0 + self.PERIOD * k

    def ticks(self, n: int) -> list[str]:
        faults, b, clock = [], self.bridge, self.clock
        names = self.cfg.robot.joint_names
        zeros = np.zeros(len(names))
        for _ in range(n):
            tick = self.tick_time(self.k)
            if self.lead > 0:   # the poll ahead, read at once (sensing ahead)
                clock.t = max(clock.t, tick - self.lead)
                b.prefetch(tick - 0.0005 - clock.t)
            else:
                clock.t = max(clock.t, tick)
            self._put_imu()
            frame = b.read()
            clock.t += self._rng.uniform(0.0005, 0.0009)   # the estimator
            clock.t = max(clock.t, tick)
            b.at_tick(0.0)
            clock.t += self._rng.uniform(0.0008, 0.0012)   # the policy
            b.write(JointCommand(t=clock.t, tick=self.k, joint_names=names, q_des=self.q0, dq_des=zeros,
                                 kp=np.full(len(names), 20.0), kd=np.full(len(names), 0.5), tau_ff=zeros))
            faults.append(frame.bridge_fault)
            self.k += 1
        return faults

    def close(self) -> None:
        self.bridge._opened = False   # nothing real to shut down
