"""The CAN hardware bridge: MIT-mode actuators on python-can buses, with the daemon's bridge lifecycle.

`open()` brings the buses up and checks that every motor answers and stands within its expected
range, without enabling any (else it refuses, listing what is wrong); `activate()` enters motor
mode with a damping command at the measured pose (the daemon's stand mode then ramps to the
default pose); `read()` asks every motor for its state (a repeat of its last command, which the
firmware answers with its state from before it) and waits `reply_timeout_s` for the replies;
`write()` converts, caps and sends the new command; `close()` damps for `shutdown_damping_s`, then
exits motor mode, and can be called twice.

Faults (a motor missing or late on `missed_replies` consecutive ticks, two replies to one frame,
a frame from an unexpected id, a bus error or bus-off, a stale IMU) are reported in the frame's
`bridge_fault`, naming the motor and its bus, so the watchdog's `bridge_fault` rule damps and its
trip event says which motor. The bridge latches the first fault too: it sends only damping until
the operator's reset (`reset_faults()`, which the daemon calls on an accepted reset).

Joint side and motor side (hw_bridge/config.py MotorConfig): q = dir·p/g + offset, dq = dir·v/g,
tau = dir·t·g; kp, kd scale by 1/g² towards the motor. Arrays are in the robot's joint order.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections import deque
from collections.abc import Callable

import numpy as np

from bus.errors import BridgeError
from bus.joint_order import JointOrder
from bus.messages import JointCommand, SensorFrame
from hw_bridge.config import CanConfig, startup_range
from hw_bridge.imu_source import ImuSource
from hw_bridge.mit_codec import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, pack_command, unpack_command
from hw_bridge.motor_bus import MotorBus, Reply

log = logging.getLogger("locokit.can")
STARTUP_REPLY_S = 0.02      # per start-up probe: a slow first answer is not yet a fault
IMU_WAIT_S = 3.0            # open(): how long to wait for the IMU's first reading
SEND_LATENCY_SAMPLES = 4096
LATE_REPLY_S = 0.1          # a reply this much later than a frame given up for lost counts as a duplicate
# Once open, a reply this far beyond the joint's start-up range (its travel) is no measurement: a corrupt frame
# or a slipped zero. Wider than the range itself, as a simulated joint presses ~0.1 rad into its soft stops.
TRAVEL_SLACK_RAD = 0.25


def _keep(samples: list[float], value: float) -> None:
    """Append a timing sample, keeping the newest SEND_LATENCY_SAMPLES or so."""
    samples.append(value)
    if len(samples) > SEND_LATENCY_SAMPLES:
        del samples[: SEND_LATENCY_SAMPLES // 2]


class CanBridge:
    """One robot on CAN. Joint arrays in messages are keyed by URDF joint names."""

    def __init__(self, config: CanConfig, joint_names: tuple[str, ...], lower_rad: np.ndarray,
                 upper_rad: np.ndarray, damping_kd: float, imu: ImuSource, *,
                 clock: Callable[[], float] = time.monotonic, period_s: float = 0.02,
                 imu_wait_s: float = IMU_WAIT_S) -> None:
        missing = [j for j in joint_names if j not in config.motors]
        if missing:
            raise BridgeError(f"[can.motors]: no motor for joints {missing}")
        self.config = config
        self.joint_names = tuple(joint_names)
        self._clock = clock
        self._imu = imu
        self._period_s = period_s
        self._imu_wait_s = imu_wait_s
        self.damping_kd = float(damping_kd)
        self.bus = MotorBus(config, clock)
        m = [config.motors[j] for j in self.joint_names]
        self._dir = np.array([x.direction for x in m], dtype=float)
        self._gear = np.array([x.gear_ratio for x in m])
        self._offset = np.array([x.zero_offset_rad for x in m])
        self._cap = np.array([x.torque_limit_nm for x in m])
        lim = [config.limits(j) for j in self.joint_names]
        self._limits = lim
        self._p_max = np.array([x.p_max for x in lim])
        self._v_max = np.array([x.v_max for x in lim])
        self._kp_max = np.array([x.kp_max for x in lim])
        self._kd_max = np.array([x.kd_max for x in lim])
        self._t_max = np.array([x.t_max for x in lim])
        self._range = np.array([startup_range(config, j, lo, hi) for j, lo, hi in
                                zip(self.joint_names, lower_rad, upper_rad, strict=True)])
        self._order = JointOrder(self.joint_names)
        n = len(self.joint_names)
        self._p = np.full(n, math.nan)          # motor side, the newest reply of each motor
        self._v = np.full(n, math.nan)
        self._t = np.full(n, math.nan)
        self._last_reply = np.full(n, -math.inf)
        self._misses = np.zeros(n, dtype=int)
        self._outstanding = np.zeros(n, dtype=int)   # frames sent minus replies received, per motor
        # when each frame still unanswered was sent, oldest first: replies come in order, so a reply answers the
        # oldest, and one more than `reply_timeout_s` after it is late, whenever the host reads it
        self._unanswered: list[deque[float]] = [deque() for _ in range(n)]
        self._late_s = np.zeros(n)   # the latest reply's lateness since the last read (0: none late)
        self._gave_up_at = np.full(n, -math.inf)      # when a frame's reply was last given up for lost
        # misses before the last read that a reply answered (-1: the last read was a miss), for voiding that answer
        # when a surplus reply shows it was a late reply to an older frame
        self._reset_from = np.full(n, -1, dtype=int)
        self._late_before_poll = np.zeros(n, dtype=bool)   # a surplus reply came in between the last read and this poll
        self._implausible: list[str] = [""] * n      # since the last read: a reply beyond the joint's travel
        self._surplus = np.zeros(n, dtype=bool)      # since the last read: more replies than frames owed
        self._frames: dict[str, bytes] = {}           # what read() repeats: the last command of each motor
        self._command_tick = -1
        self._reads = 0
        self._opened = False
        self._active = False
        self.latched = ""                      # the first fault, until reset_faults()
        self.faults_seen = 0
        # timing samples (the newest SEND_LATENCY_SAMPLES or so), seconds on the bridge's clock
        self.send_latency_s: list[float] = []  # write(): from the call to the last frame sent
        self.exchange_s: list[float] = []      # read(): from the poll's first frame to the last reply
        self.command_latency_s: list[float] = []  # the tick's start (at_tick() or read()) to its last command frame
        self.state_age_s: list[float] = []     # from the poll read() used to the last command frame sent
        self.reply_latency_s: list[float] = []  # each reply's arrival after its frame (polls and commands alike)
        self._read_at: float | None = None     # read() called
        self._tick_at: float | None = None     # the tick's deadline, from at_tick() (without a daemon: None)
        self._polled: tuple[float, float] | None = None   # a poll sent ahead of read() (prefetch): first, last frame
        self._poll_at: float | None = None     # the poll the current tick's state came from (its first frame)
        self.poll_lead_s = config.poll_lead_s  # how long before the tick the daemon calls prefetch() (0: never)
        self._sent_at = 0.0                    # the clock after the newest send's last frame

    # -- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        """Buses up; every motor must answer and stand within its expected range. No motor is enabled."""
        if self._opened:
            return
        self.bus.open()
        try:
            problems = self._probe()
            problems += self._wait_for_imu()
        except BaseException:
            self.bus.close()
            raise
        if problems:
            self.bus.close()
            raise BridgeError("CAN start-up refused, no motor was enabled: " + "; ".join(problems))
        self._frames = {j: EXIT_MOTOR_MODE for j in self.joint_names}
        self._opened = True

    def activate(self) -> None:
        """Enter motor mode on every motor, holding a damping command at the measured pose."""
        if not self._opened:
            raise BridgeError("can bridge: activate() before open()")
        if self._active:
            return
        self.bus.drain()
        self.bus.take_replies()
        self._send({j: ENTER_MOTOR_MODE for j in self.joint_names})
        self.bus.receive(self._clock() + STARTUP_REPLY_S, self.joint_names)
        replies = self.bus.take_replies()
        silent = [self._name(j) for j in self.joint_names if not replies[j]]
        self._take(replies)
        self._late_s[:] = 0.0   # a slow first answer is not yet a fault (STARTUP_REPLY_S)
        if silent:
            self._send({j: EXIT_MOTOR_MODE for j in self.joint_names})
            raise BridgeError(f"CAN activate refused: no answer to enter motor mode from {silent}; "
                              "sent exit motor mode to every motor")
        self._active = True
        q = self._joint_q()
        n = len(self.joint_names)
        self._send_command(q, np.zeros(n), np.zeros(n), np.full(n, self.damping_kd), np.zeros(n), q)

    def close(self) -> None:
        """Damp for `shutdown_damping_s`, exit motor mode on every motor, release the buses. Safe twice."""
        if not self._opened:
            return
        try:
            if self._active:
                end = self._clock() + self.config.shutdown_damping_s
                try:
                    while self._clock() < end:
                        self._damp_once()
                        time.sleep(min(self._period_s, max(0.0, end - self._clock())))
                finally:
                    for _ in range(2):
                        self._send({j: EXIT_MOTOR_MODE for j in self.joint_names})
                        self.bus.receive(self._clock() + self.config.reply_timeout_s, self.joint_names)
                        self.bus.take_replies()
        finally:
            self._active = False
            self._opened = False
            self.bus.close()

    def __enter__(self) -> CanBridge:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_opened", False):
            warnings.warn("CanBridge was not closed: its motors may still be in motor mode", ResourceWarning,
                          stacklevel=1)

    # -- I/O -------------------------------------------------------------------------------
    def read(self) -> SensorFrame:
        self._read_at = self._clock()
        if not self._opened:
            raise BridgeError("can bridge: read() before open()")
        faults = self._exchange()
        reading = self._imu.latest()
        if reading is None:
            raise BridgeError("imu: no reading")
        t_imu, quat, gyro, accel = reading
        now = self._clock()
        stale = self.config.imu.stale_timeout_s
        if now - t_imu > stale:
            faults.append(f"imu ({self.config.imu.source}): newest reading {(now - t_imu) * 1e3:.0f} ms old "
                          f"(stale after {stale * 1e3:.0f} ms)")
        if faults:
            self.faults_seen += 1
            if not self.latched:
                self.latched = faults[0]
                log.error("CAN fault, damping until the operator's reset: %s", faults[0])
        self._reads += 1
        return SensorFrame(
            t=now, tick=self._reads, imu_quat=np.asarray(quat, dtype=float), gyro=np.asarray(gyro, dtype=float),
            accel=np.asarray(accel, dtype=float), joint_names=self.joint_names, q=self._joint_q(),
            dq=self._dir * self._v / self._gear, tau=self._dir * self._t * self._gear,
            command_tick=self._command_tick, bridge_fault="; ".join(faults),
        )

    def write(self, cmd: JointCommand) -> JointCommand:
        """Send a command (any joint order, by name); returns it as applied (capped, clamped), in robot order."""
        t0 = self._clock()
        if not self._active:
            raise BridgeError("can bridge: write() before activate()")
        try:
            order = self._order.indices(cmd.joint_names)
        except ValueError as exc:
            raise BridgeError(f"joint command: {exc}") from None
        fields = np.stack([cmd.q_des, cmd.dq_des, cmd.kp, cmd.kd, cmd.tau_ff])[:, order]
        if not np.all(np.isfinite(fields)):
            raise BridgeError("joint command: non-finite value; the bridge keeps its last command")
        q = self._joint_q()
        if self.latched:   # a fault holds damping until the operator's reset, whatever is asked
            n = len(q)
            fields = np.stack([q, np.zeros(n), np.zeros(n), np.full(n, self.damping_kd), np.zeros(n)])
        applied = self._send_command(*fields, q)
        self._command_tick = int(cmd.tick)
        _keep(self.send_latency_s, self._sent_at - t0)
        if self._read_at is not None:   # once per tick: read() (and at_tick()), then this write()
            start = self._read_at if self._tick_at is None else self._tick_at
            _keep(self.command_latency_s, self._sent_at - start)
            if self._poll_at is not None:
                _keep(self.state_age_s, self._sent_at - self._poll_at)
            self._read_at = self._tick_at = None
        return JointCommand(t=cmd.t, tick=cmd.tick, joint_names=self.joint_names, q_des=applied[0],
                            dq_des=applied[1], kp=applied[2], kd=applied[3], tau_ff=applied[4])

    def timing_samples(self) -> dict[str, list[float]]:
        """The newest timing samples, seconds (what `locokit run`'s summary reports as `bridge_timing_ms`)."""
        return {"read_round_trip": list(self.exchange_s), "write_to_last_frame": list(self.send_latency_s),
                "tick_to_last_command": list(self.command_latency_s), "poll_to_last_command": list(self.state_age_s),
                "reply_latency": list(self.reply_latency_s)}

    def prefetch(self, wait_s: float = 0.0) -> None:
        """Poll every motor now, ahead of the tick, and take the replies that come within `wait_s` (and within
        the reply timeout), so that the tick's read() finds them taken and does not wait out the round trip. The
        daemon calls it `poll_lead_s` before each tick; the state read is then that much older, which
        `poll_to_last_command` reports. Before open() it does nothing."""
        if self._opened and self._polled is None:
            self._polled = self._poll()
            if wait_s > 0:
                self.bus.receive(min(self._clock() + wait_s, self._polled[1] + self.config.reply_timeout_s),
                                 counts=self._owed())

    def at_tick(self, late_s: float = 0.0) -> None:
        """The daemon's tick starts now, `late_s` after its deadline: `tick_to_last_command` counts from that
        deadline, whether read() comes after this call or came before it (sensed ahead of the tick). Without it,
        from read()."""
        self._tick_at = self._clock() - late_s

    def reset_faults(self) -> bool:
        """The operator's reset: clears the latched fault if every motor answered on the last read."""
        if self.latched and np.all(self._misses == 0):
            log.warning("CAN fault cleared by the operator's reset: %s", self.latched)
            self.latched = ""
        return not self.latched

    @property
    def fault(self) -> str:
        return self.latched

    # -- internals -------------------------------------------------------------------------
    def _name(self, joint: str) -> str:
        m = self.config.motors[joint]
        return f"motor {joint} (bus {m.bus}, id {m.can_id})"

    def _joint_q(self, i: int | slice = slice(None), p: float | np.ndarray | None = None) -> np.ndarray:
        """Joint angles of motors i from motor positions p (default: the last taken replies)."""
        return self._dir[i] * (self._p[i] if p is None else p) / self._gear[i] + self._offset[i]

    def _send(self, frames: dict[str, bytes]) -> float:
        self._sent_at = self.bus.send(frames)
        for j in frames:
            i = self._index(j)
            self._outstanding[i] += 1
            self._unanswered[i].append(self._sent_at)
        return self._sent_at

    def _give_up(self, i: int) -> None:
        """Every frame of motor i still unanswered is given up for lost."""
        self._outstanding[i] = 0
        self._unanswered[i].clear()

    def _owed(self) -> dict[str, int]:
        """Replies still owed per motor (frames sent minus replies taken), the poll's among them."""
        return {j: max(1, int(n)) for j, n in zip(self.joint_names, self._outstanding, strict=True)}

    def _index(self, joint: str) -> int:
        return self.joint_names.index(joint)

    def _take(self, replies: dict[str, list[Reply]]) -> None:
        timeout = self.config.reply_timeout_s
        for i, j in enumerate(self.joint_names):
            if replies[j]:
                # Replies carry no sequence number: with more than were owed, which one answers the poll is not
                # known, so none of them is taken as the joint's state (once open; the read neither answers nor misses).
                self._surplus[i] = self._opened and len(replies[j]) > max(0, int(self._outstanding[i]))
                plausible = [r for r in replies[j] if not self._opened or self._within_travel(i, r)]
                if plausible and not self._surplus[i]:
                    r = plausible[-1]
                    self._p[i], self._v[i], self._t[i], self._last_reply[i] = r.p, r.v, r.t, r.rx_time
                self._outstanding[i] -= len(replies[j])
                sent = self._unanswered[i]
                for reply in replies[j]:
                    if sent:
                        late = reply.rx_time - sent.popleft()
                        if self._active:
                            _keep(self.reply_latency_s, late)
                        if late > timeout:
                            self._late_s[i] = late

    def _within_travel(self, i: int, r: Reply) -> bool:
        q = self._joint_q(i, r.p)
        lo, hi = self._range[i]
        if lo - TRAVEL_SLACK_RAD <= q <= hi + TRAVEL_SLACK_RAD:
            return True
        self._implausible[i] = (f"{self._name(self.joint_names[i])}: a reply at {q:+.3f} rad, more than "
                                f"{TRAVEL_SLACK_RAD:g} rad beyond its travel [{lo:+.3f}, {hi:+.3f}] rad: not taken "
                                "as its state (a corrupt reply, or its zero slipped)")
        return False

    def _probe(self) -> list[str]:
        """Ask every motor for its state with exit-motor-mode frames (a no-op in rest mode)."""
        answered: set[str] = set()
        for _ in range(self.config.startup_attempts):
            ask = {j: EXIT_MOTOR_MODE for j in self.joint_names if j not in answered}
            if not ask:
                break
            self._send(ask)
            self.bus.receive(self._clock() + STARTUP_REPLY_S, ask)
            replies = self.bus.take_replies()
            self._take(replies)
            answered |= {j for j in ask if replies[j]}
            for j in ask:
                if not replies[j]:
                    self._gave_up_at[self._index(j)] = self._clock()   # asked again: its late reply is no duplicate
        # a second motor on one id answers each probe twice: its replies come within a start-up wait
        self.bus.receive(self._clock() + STARTUP_REPLY_S)
        self._take(self.bus.take_replies())
        problems = [f"{a.bus}: {a.detail}" for a in self.bus.take_anomalies()]
        problems += [f"{self._name(j)}: {-self._outstanding[i]} more replies than probes (two motors with one id?)"
                     for i, j in enumerate(self.joint_names) if self._outstanding[i] < 0]
        q = self._joint_q()
        for i, j in enumerate(self.joint_names):
            lo, hi = self._range[i]
            if j not in answered:
                problems.append(f"{self._name(j)}: no reply to {self.config.startup_attempts} probes")
            elif not lo <= q[i] <= hi:
                problems.append(f"{self._name(j)}: at {q[i]:+.3f} rad, expected within [{lo:+.3f}, {hi:+.3f}] rad "
                                "(check its zero_offset_rad and direction, or move the joint)")
        for i in range(len(self.joint_names)):
            self._give_up(i)
        return problems

    def _wait_for_imu(self) -> list[str]:
        """Until the IMU gives a fresh, finite reading: a stale or NaN one is no ground to enable motors on."""
        end = self._clock() + self._imu_wait_s
        why = "no reading"
        while True:
            reading = self._imu.latest()
            if reading is not None:
                t_imu, *values = reading
                age = self._clock() - t_imu
                if not all(np.all(np.isfinite(v)) for v in values):
                    why = "only non-finite readings"
                elif age > self.config.imu.stale_timeout_s:
                    why = f"only stale readings (the newest {age * 1e3:.0f} ms old)"
                else:
                    return []
            if self._clock() > end:
                return [f"imu ({self.config.imu.source}): {why} within {self._imu_wait_s:g} s"]
            time.sleep(0.005)

    def _poll(self) -> tuple[float, float]:
        """Take what arrived since the last exchange, then ask every motor for its state (a repeat of its last
        command); the clock at the poll's first and last frame."""
        self.bus.drain()
        self._take(self.bus.take_replies())
        self._late_before_poll = self._outstanding < 0
        t_first = self._clock()
        return t_first, self._send(self._frames) if self._frames else t_first

    def _exchange(self) -> list[str]:
        """One state exchange: the poll (sent now, or ahead by prefetch()), its replies; the faults."""
        cfg = self.config
        prefetched = self._polled is not None
        t_first, t_poll = self._polled if prefetched else self._poll()
        self._polled = None
        self._poll_at = t_first
        deadline = t_poll + cfg.reply_timeout_s
        self.bus.receive(deadline, counts=self._owed())
        replies = self.bus.take_replies()
        self._take(replies)
        if not prefetched:   # a prefetched poll's replies waited for the tick: no round trip to see
            _keep(self.exchange_s, self._clock() - t_first)
        faults = []
        now = self._clock()
        for i, j in enumerate(self.joint_names):
            # Replies are in order but carry no sequence number: after a frame was given up, a reply one or two
            # ticks late can pass for a later poll's answer. The surplus reply that follows gives it away: that
            # answer was an older frame's, so the read it reset counts as a miss after all.
            voided = self._late_before_poll[i] and self._reset_from[i] >= 0
            if voided:
                self._misses[i] = self._reset_from[i] + 1
            # in order, the poll's is the last reply owed: one still owed means the poll's is not in; and every
            # reply since the last read must have come within the timeout of its frame (the command's too)
            late = self._late_s[i]
            self._late_s[i] = 0.0
            answered = bool(replies[j]) and self._outstanding[i] <= 0 and not late
            surplus, self._surplus[i] = self._surplus[i], False
            if self._implausible[i]:
                faults.append(self._implausible[i])
                self._implausible[i] = ""
            if answered and surplus:
                pass   # which reply answers the poll is not known: the state stays the last taken, the read neither
                # answers nor misses, and a duplicate that persists is a fault below
            elif answered and not voided:
                self._reset_from[i] = self._misses[i]
                self._misses[i] = 0
            else:
                self._reset_from[i] = -1
                if not answered:
                    # Each frame left unanswered is a tick's missing reply: the command's belongs to the last tick,
                    # the poll's to this one. So a read that finds neither answered counts two, as one lost reply
                    # cannot; else a delay of a tick begun between a poll and its command would be one miss, after
                    # which every late reply is on time for the frame a tick younger.
                    self._misses[i] += max(1, len(self._unanswered[i]))
                    # every frame still unanswered is given up: a late reply to one is then a surplus, not an answer
                    self._give_up(i)
                    self._gave_up_at[i] = now
                if self._misses[i] >= cfg.missed_replies:
                    age = now - self._last_reply[i]
                    how = " (a late reply passed for a later poll's)" if voided else ""
                    if late:
                        how += f" (a reply came {late * 1e3:.1f} ms after its frame)"
                    faults.append(f"{self._name(j)}: no reply within the {cfg.reply_timeout_s * 1e3:.1f} ms reply "
                                  f"timeout for {self._misses[i]} consecutive ticks{how} (last reply "
                                  f"{age * 1e3:.0f} ms ago)")
            if self._outstanding[i] < 0:
                if now - self._gave_up_at[i] > LATE_REPLY_S:   # not the late reply of a frame given up for lost
                    faults.append(f"{self._name(j)}: {-self._outstanding[i]} more replies than frames sent "
                                  "(a duplicated reply: two motors with one id?)")
                self._outstanding[i] = 0
        seen: dict[str, int] = {}   # a flood of one anomaly is one fault with its count, not thousands
        for a in self.bus.take_anomalies():
            if a.kind == "malformed":
                continue   # counted and dropped; the motor's missing reply is what trips, if it persists
            where = self._name(a.joint) if a.joint else f"bus {a.bus}"
            text = f"{where}: {a.detail}"
            seen[text] = seen.get(text, 0) + 1
        faults += [text if n == 1 else f"{text} (x{n})" for text, n in seen.items()]
        return faults

    def _damp_once(self) -> None:
        self.bus.drain()
        self._take(self.bus.take_replies())
        q = self._joint_q()
        n = len(q)
        self._send_command(q, np.zeros(n), np.zeros(n), np.full(n, self.damping_kd), np.zeros(n), q)

    def _send_command(self, q_des, dq_des, kp, kd, tau_ff, q) -> np.ndarray:
        """Cap, convert to motor units, clamp to each actuator's range, pack, send; returns the joint-side
        command as applied (5, n): as the firmware decodes the frames, quantised to its steps."""
        kp = np.maximum(kp, 0.0)
        kd = np.maximum(kd, 0.0)
        tau_ff = np.clip(tau_ff, -self._cap, self._cap)
        # The spring's share of the torque cap: |kp (q_des - q)| <= cap - |tau_ff| at the measured pose.
        reach = np.where(kp > 0, (self._cap - np.abs(tau_ff)) / np.maximum(kp, 1e-12), np.inf)
        known = np.isfinite(q)
        q_des = np.where(known, np.clip(q_des, q - reach, q + reach), q_des)
        g, d = self._gear, self._dir
        p_m = np.clip(d * (q_des - self._offset) * g, -self._p_max, self._p_max)
        v_m = np.clip(d * dq_des * g, -self._v_max, self._v_max)
        kp_m = np.clip(kp / g**2, 0.0, self._kp_max)
        kd_m = np.clip(kd / g**2, 0.0, self._kd_max)
        t_m = np.clip(d * tau_ff / g, -self._t_max, self._t_max)
        frames = {j: pack_command(self._limits[i], p_m[i], v_m[i], kp_m[i], kd_m[i], t_m[i])
                  for i, j in enumerate(self.joint_names)}
        self._send(frames)
        self._frames = frames
        # What the firmware decodes (quantised to its steps), not what was asked for.
        sent = np.array([unpack_command(self._limits[i], frames[j]) for i, j in enumerate(self.joint_names)]).T
        return np.stack([d * sent[0] / g + self._offset, d * sent[1] / g, sent[2] * g**2, sent[3] * g**2,
                         d * sent[4] * g])
