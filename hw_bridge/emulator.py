"""The CAN emulator: the robot behind the CAN bridge, as MuJoCo physics answering MIT frames.

The physics is the sim bridge's own (sim_bridge.bridge.MujocoBridge on sim_bridge.model.build_model,
its joint PD at every step, its IMU noise model and ground truth), stepped at 1 kHz on the wall
clock in batches between CAN events. Each joint's motor is a `MotorFirmware` on the bus and id of
the run config's [can] section: it answers every frame with its state from before the frame,
converted to the motor's side through the same direction, zero offset and gear ratio the bridge
undoes, and goes limp on its firmware timeout. Every frame and reply occupies its bus for its
wire time at the bus's bitrate (135 µs for 8 bytes at 1 Mbit/s, worst-case stuffing), so replies
queue as they would on the wire. IMU samples (`ImuSample`) and `GroundTruth` are published at
`imu_rate_hz` on the bus, or handed to in-process sinks. Faults are injected by spec
(hw_bridge/fault_injection.py).

The robot is held at its spawn pose (the default pose) until a motor in motor mode is first
commanded with stiffness, as a robot on its stand is set down once it holds itself: physics
starts there, as `locokit sim` starts with the first command (`release="at_start"`: the robot drops
limp at once).
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import logging
import math
import select
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus.errors import ConfigError
from bus.messages import GroundTruth, ImuSample, JointCommand
from hw_bridge.fault_injection import InjectedFault
from hw_bridge.firmware import MotorFirmware
from hw_bridge.motor_bus import CAN_ERR_BUSOFF, bus_fds, frame_time_s, open_can_bus

log = logging.getLogger("locokit.emulate_can")
PHYSICS_DT_S = 0.001
MAX_BEHIND_S = 0.02          # physics further behind the wall clock than this skips ahead instead of bursting
SETPOINT_REFRESH_S = 0.005   # firmware timeouts are looked at this often even without frames
POLL_SLEEP_S = 100e-6
STAMP_WINDOW_S = 0.02        # a frame's send stamp older than this (or in the future) is not taken for its send time


@dataclass
class EmulatorReport:
    wall_time_s: float = 0.0
    sim_time_s: float = 0.0
    steps: int = 0
    skipped_steps: int = 0
    released_at_s: float | None = None     # wall seconds from start when physics started
    frames_received: dict[str, int] = field(default_factory=dict)
    replies_sent: dict[str, int] = field(default_factory=dict)
    bus_busy_s: dict[str, float] = field(default_factory=dict)   # wire time of every frame, per bus
    firmware_timeouts: int = 0
    enter_motor_mode: int = 0
    imu_samples: int = 0
    fell: bool = False
    fall_time_s: float | None = None          # sim time of the first fall (tilt past the robot's, or trunk contact)
    fell_under_control: bool = False          # a fall while a motor held stiffness (not the damped sink of a stop)
    min_base_height_m: float | None = None
    distance_x_m: float = 0.0
    path_length_m: float = 0.0             # the base's xy path, m
    mean_vx_body_mps: float | None = None  # forward base velocity (truth), mean over the samples after release
    diverged: str = ""

    @property
    def real_time_factor(self) -> float:
        run = self.wall_time_s - (self.released_at_s or 0.0)
        return self.sim_time_s / run if run > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self) | {"real_time_factor": self.real_time_factor}


class CanEmulator:
    """Emulated motors on python-can buses over one MuJoCo robot; `run()` in this thread or `start()` one."""

    def __init__(self, cfg, *, faults: Iterable[InjectedFault] = (), seed: int = 0, transport=None,
                 imu_sink: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None,
                 truth_sink: Callable[[GroundTruth], None] | None = None, release: str = "on_stiffness",
                 imu_rate_hz: float = 200.0, clock: Callable[[], float] = time.monotonic) -> None:
        from bus import topics
        from sim_bridge.bridge import MujocoBridge
        from sim_bridge.model import build_model

        if cfg.can is None:
            raise ConfigError(f"{cfg.path}: the CAN emulator needs a [can] section (buses and motors)")
        if release not in ("on_stiffness", "at_start"):
            raise ConfigError(f"release: expected on_stiffness or at_start, got {release!r}")
        self.cfg, self.can = cfg, cfg.can
        built = build_model(dataclasses.replace(cfg.robot.model, physics_dt_s=PHYSICS_DT_S))
        sim = dataclasses.replace(cfg.robot.sim_config(), command_timeout_s=1e9)  # the firmware times out instead
        self.sim = MujocoBridge(built, sim, np.random.default_rng(seed))
        self.built = built
        self.joint_names = built.joint_names
        self._clock = clock
        self._transport = transport
        self._imu_sink, self._truth_sink = imu_sink, truth_sink
        self._imu_period = 1.0 / imu_rate_hz
        self._release_at_start = release == "at_start"
        self._keys = {t: topics.key(cfg.robot_id, t) for t in ("imu", "truth")} if transport is not None else {}
        m = [self.can.motors[j] for j in self.joint_names]
        self._dir = np.array([x.direction for x in m], dtype=float)
        self._gear = np.array([x.gear_ratio for x in m])
        self._offset = np.array([x.zero_offset_rad for x in m])
        self.firmware = {j: MotorFirmware(self.can.motors[j].can_id, self.can.limits(j), self.can.firmware_timeout_s)
                         for j in self.joint_names}
        self._index = {j: i for i, j in enumerate(self.joint_names)}
        self._by_id = {(mc.bus, mc.can_id): j for j, mc in self.can.motors.items()}
        self._faults: list[InjectedFault] = list(faults)
        self._lock = threading.Lock()
        self._buses: dict[str, Any] = {}
        self._fds: dict[int, str] | None = None
        self._pending: list[tuple[float, int, str, Any]] = []   # (due, seq, bus, message) replies on the wire
        self._seq = itertools.count()
        self._bus_free = {b: 0.0 for b in self.can.buses}
        self._bus_off_sent: set[InjectedFault] = set()
        self._enabled_at: float | None = None
        self._held = True
        self._sim_origin = 0.0     # wall seconds (from start) at which sim time 0 is
        self._dirty = True
        self._imu_seq = 0
        self._x0: float | None = None
        self._last_xy: np.ndarray | None = None
        self._vx_sum, self._vx_n = 0.0, 0
        self.report = EmulatorReport(frames_received=dict.fromkeys(self.can.buses, 0),
                                     replies_sent=dict.fromkeys(self.can.buses, 0),
                                     bus_busy_s=dict.fromkeys(self.can.buses, 0.0))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._wall_offset = 0.0

    # -- control from outside --------------------------------------------------------------
    def inject(self, fault: InjectedFault) -> None:
        with self._lock:
            self._faults.append(fault)

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()
            self._bus_off_sent.clear()

    def since_enabled(self) -> float | None:
        return None if self._enabled_at is None else self._now() - self._enabled_at

    def start(self) -> CanEmulator:
        """Open and run in a thread until `stop()`."""
        self.open()
        self._thread = threading.Thread(target=self._run_loop, name="can-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> EmulatorReport:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.close()
        return self.report

    # -- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        for name, b in self.can.buses.items():
            self._buses[name] = open_can_bus(name, b)
        self._fds = bus_fds(self._buses)
        self.sim.open()
        self.sim.activate()
        self._t0 = self._clock()
        self._wall_offset = time.time()    # the wall clock at this clock's start: frames' stamps -> this clock
        if self._release_at_start:
            self._release(0.0)

    def close(self) -> None:
        for bus in self._buses.values():
            try:
                bus.shutdown()
            except Exception:  # shutting down must reach every bus
                log.exception("closing a CAN bus")
        self._buses.clear()

    def run(self, duration_s: float | None = None) -> EmulatorReport:
        """Open, run until `duration_s` of wall time (None: until stop() or Ctrl-C), close."""
        self.open()
        try:
            self._run_loop(duration_s)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()
        return self.report

    # -- the loop --------------------------------------------------------------------------
    def _now(self) -> float:
        return self._clock() - self._t0

    def _run_loop(self, duration_s: float | None = None) -> None:
        try:
            self._loop(duration_s)
        finally:
            r = self.report
            r.wall_time_s, r.sim_time_s, r.diverged = self._now(), self.sim.time, self.sim.diverged
            r.firmware_timeouts = sum(f.timeouts for f in self.firmware.values())
            r.enter_motor_mode = sum(f.entered for f in self.firmware.values())

    def _loop(self, duration_s: float | None) -> None:
        dt = PHYSICS_DT_S
        next_pub = 0.0
        next_refresh = 0.0
        while not self._stop.is_set():
            now = self._now()
            if duration_s is not None and now >= duration_s:
                break
            if not self._held and not self.sim.diverged:
                if now >= next_refresh or self._dirty:
                    self._apply_setpoints(now)
                    next_refresh = now + SETPOINT_REFRESH_S
                target = now - self._sim_origin
                behind = target - self.sim.time
                if behind > MAX_BEHIND_S:
                    skipped = int((behind - dt) / dt)
                    self._sim_origin += skipped * dt
                    self.report.skipped_steps += skipped
                    target = now - self._sim_origin
                while self.sim.time < target - 0.5 * dt and not self.sim.diverged:
                    self.sim.step()
                    self.report.steps += 1
            self._bus_faults(now)
            self._send_due(now)
            if now >= next_pub:
                self._publish()
                next_pub += self._imu_period
                if next_pub < now:
                    next_pub = now + self._imu_period
            wake = next_pub
            if not self._held:
                wake = min(wake, self._sim_origin + self.sim.time + dt)
            self._receive_until(wake)   # sends each reply as it falls due

    def _receive_until(self, wake: float) -> None:
        while True:
            got = self._poll_once()
            now = self._now()
            # A motor's reply leaves when its wire time is over, not at the loop's next physics step: real
            # firmware answers within tens of microseconds, and a poll's round trip is what the bridge waits on.
            if self._pending and self._pending[0][0] <= now:
                self._send_due(now)
            remaining = wake - now
            if remaining <= 0:
                return
            if self._pending:
                remaining = min(remaining, max(0.0, self._pending[0][0] - now))
            if not got and remaining > 0:
                if self._fds:
                    select.select(list(self._fds), [], [], remaining)
                else:
                    time.sleep(min(POLL_SLEEP_S, remaining))
            if self._stop.is_set():
                return

    def _poll_once(self) -> bool:
        got = False
        for name, bus in self._buses.items():
            while True:
                try:
                    msg = bus.recv(timeout=0)
                except Exception:  # a broken datagram is dropped, the loop goes on
                    log.warning("receiving on %s failed", name, exc_info=True)
                    break
                if msg is None:
                    break
                got = True
                self._on_frame(name, msg)
        return got

    # -- frames ----------------------------------------------------------------------------
    def _active_faults(self, target: str) -> list[InjectedFault]:
        since = self.since_enabled()
        with self._lock:
            return [f for f in self._faults if f.target == target and f.active(since)]

    def _on_frame(self, bus_name: str, msg) -> None:
        import can

        b = self.can.buses[bus_name]
        if msg.is_error_frame or msg.is_extended_id or msg.arbitration_id == b.host_id:
            return   # our own replies, looped back; nothing the motors act on
        now = self._now()
        if any(f.kind == "busoff" for f in self._active_faults(bus_name)):
            return
        joint = self._by_id.get((bus_name, msg.arbitration_id))
        if joint is None:
            return
        data = bytes(msg.data)
        self.report.frames_received[bus_name] += 1
        arrive = max(self._sent_at(msg, now), self._bus_free[bus_name]) + frame_time_s(len(data), b.bitrate)
        self._bus_free[bus_name] = arrive
        self.report.bus_busy_s[bus_name] += frame_time_s(len(data), b.bitrate)
        faults = {f.kind: f for f in self._active_faults(joint)}
        if "silent" in faults:
            return
        fw = self.firmware[joint]
        was_enabled = fw.motor_mode
        p, v, t = self._motor_state(joint)
        reply = fw.receive(data, now, p, v, t)
        self._dirty = True
        if fw.motor_mode and not was_enabled and self._enabled_at is None:
            self._enabled_at = now
        if self._held and fw.motor_mode and fw.setpoint[2] > 0:
            self._release(now)
        if "drop" in faults:
            return
        if "corrupt" in faults:
            reply = reply[:4]
        if "wrong_id" in faults:
            bad = faults["wrong_id"].param
            reply = bytes([int(bad) if not math.isnan(bad) else (reply[0] + 100) & 0xFF]) + reply[1:]
        copies = 2 if "duplicate" in faults else 1
        for _ in range(copies):
            wire = frame_time_s(len(reply), b.bitrate)
            due = max(arrive, self._bus_free[bus_name]) + wire
            self._bus_free[bus_name] = due
            self.report.bus_busy_s[bus_name] += wire
            if "delay" in faults:
                due += faults["delay"].param * 1e-3
            out = can.Message(arbitration_id=b.host_id, data=reply, is_extended_id=False)
            heapq.heappush(self._pending, (due, next(self._seq), bus_name, out))

    def _sent_at(self, msg, now: float) -> float:
        """When the frame went onto the bus, on this clock: its kernel (udp_multicast) or send (virtual) stamp on the
        wall clock. The buses run in parallel, so the wire time starts there, not when this one thread gets to the
        frame; a stamp outside the last STAMP_WINDOW_S (another clock, no stamp) counts as now."""
        sent = msg.timestamp - self._wall_offset
        return sent if now - STAMP_WINDOW_S <= sent <= now else now

    def _send_due(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            _, _, bus_name, msg = heapq.heappop(self._pending)
            if any(f.kind == "busoff" for f in self._active_faults(bus_name)):
                continue
            try:
                self._buses[bus_name].send(msg, timeout=0.001)
                self.report.replies_sent[bus_name] += 1
            except Exception:
                log.warning("sending a reply on %s failed", bus_name, exc_info=True)

    def _bus_faults(self, now: float) -> None:
        import can

        for name in self.can.buses:
            for f in self._active_faults(name):
                if f.kind == "busoff" and f not in self._bus_off_sent:
                    self._bus_off_sent.add(f)
                    err = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False,
                                      data=bytes(8))
                    try:
                        self._buses[name].send(err, timeout=0.001)
                    except Exception:
                        log.warning("sending the bus-off error frame on %s failed", name, exc_info=True)

    # -- physics ---------------------------------------------------------------------------
    def _motor_state(self, joint: str) -> tuple[float, float, float]:
        """The motor's position, velocity and torque at its shaft, from the joint's."""
        i = self._index[joint]
        d, b = self.sim.data, self.built
        q, dq, tau = d.qpos[b.qpos_adr[i]], d.qvel[b.dof_adr[i]], d.ctrl[b.actuator_ids[i]]
        g, s = self._gear[i], self._dir[i]
        return float(s * (q - self._offset[i]) * g), float(s * dq * g), float(s * tau / g)

    def _apply_setpoints(self, now: float) -> None:
        """Each motor's effective setpoint (limp when not enabled, timed out or dead), to the joint PD."""
        n = len(self.joint_names)
        sp = np.zeros((5, n))
        for i, j in enumerate(self.joint_names):
            if any(f.kind == "silent" for f in self._active_faults(j)):
                continue
            sp[:, i] = self.firmware[j].effective(now)
        g, s = self._gear, self._dir
        cmd = JointCommand(t=self.sim.time, tick=0, joint_names=self.joint_names,
                           q_des=s * sp[0] / g + self._offset, dq_des=s * sp[1] / g, kp=sp[2] * g**2,
                           kd=sp[3] * g**2, tau_ff=s * sp[4] * g)
        self.sim.write(cmd)
        self._dirty = False

    def _release(self, now: float) -> None:
        self._held = False
        self._sim_origin = now - self.sim.time
        self.report.released_at_s = now
        log.info("physics released at %.3f s", now)

    # -- outputs ---------------------------------------------------------------------------
    def _publish(self) -> None:
        frame = self.sim.read()
        truth = self.sim.ground_truth()
        self._imu_seq += 1
        self.report.imu_samples += 1
        self._judge(truth)
        if self._imu_sink is not None:
            self._imu_sink(frame.imu_quat, frame.gyro, frame.accel)
        if self._truth_sink is not None:
            self._truth_sink(truth)
        if self._transport is not None:
            self._transport.publish(self._keys["imu"], ImuSample(
                t=frame.t, tick=self._imu_seq, quat=frame.imu_quat, gyro=frame.gyro, accel=frame.accel,
                source="emulate-can", seq=self._imu_seq))
            self._transport.publish(self._keys["truth"], truth)

    def _judge(self, truth: GroundTruth) -> None:
        r = self.report
        z = float(truth.base_pos[2])
        r.min_base_height_m = z if r.min_base_height_m is None else min(r.min_base_height_m, z)
        if self._x0 is None:
            self._x0 = float(truth.base_pos[0])
        r.distance_x_m = float(truth.base_pos[0]) - self._x0
        xy = np.array(truth.base_pos[:2])
        if self._last_xy is not None:
            r.path_length_m += float(np.linalg.norm(xy - self._last_xy))
        self._last_xy = xy
        if not self._held and not r.fell:
            self._vx_sum += float(truth.base_lin_vel_body[0])
            self._vx_n += 1
            r.mean_vx_body_mps = self._vx_sum / self._vx_n
        _, x, y, _ = truth.base_quat
        tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))
        if not r.fell and (truth.base_contact or tilt > self.cfg.robot.fall_tilt_rad):
            r.fell, r.fall_time_s = True, truth.t
            r.fell_under_control = any(fw.motor_mode and fw.setpoint[2] > 0 for fw in self.firmware.values())


def run_emulator(cfg, *, faults: Iterable[str] = (), seed: int = 0, duration_s: float | None = None,
                 release: str = "on_stiffness", imu_rate_hz: float | None = None) -> EmulatorReport:
    """`locokit emulate-can`: the emulator on the config's buses, publishing from its [bus.sim] session."""
    import gc

    from deploy.stack import TRANSPORTS, resolve
    from hw_bridge.fault_injection import parse_fault

    if cfg.can is None:
        raise ConfigError(f"{cfg.path}: the CAN emulator needs a [can] section (buses and motors)")
    injected = [parse_fault(f, tuple(cfg.can.motors), tuple(cfg.can.buses)) for f in faults]
    transport = resolve(TRANSPORTS, "bus", cfg.bus.kind)(cfg.bus.sim)
    try:
        emulator = CanEmulator(cfg, faults=injected, seed=seed, transport=transport, release=release,
                               imu_rate_hz=imu_rate_hz or cfg.can.imu.rate_hz)
        gc.collect()
        gc.freeze()
        return emulator.run(duration_s)
    finally:
        transport.close()
