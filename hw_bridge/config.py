"""The run config's [can] section: buses, motors and timeouts of the CAN hardware bridge (docs/hardware.md).

Built by bus.records.build into frozen dataclasses, so an unknown key, a missing one or a wrong type
is refused with the file and key; the checks here add what the hardware needs (one motor per joint,
unique ids per bus, ranges that cover the joint's travel and torque). `check_against_robot` checks
the joints against the URDF's once the robot is known.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus.errors import ConfigError
from bus.records import require
from hw_bridge.imu_config import ImuConfig
from hw_bridge.mit_codec import ACTUATORS, MitLimits

MAX_STANDARD_ID = 0x7FF
BITRATES = (125_000, 250_000, 500_000, 1_000_000)


@dataclass(frozen=True, slots=True)
class CanBusConfig:
    """One CAN bus (one per leg is the usual layout)."""

    channel: str                    # socketcan: "can0"; udp_multicast: a group address; virtual: any name
    interface: str = "socketcan"    # any python-can interface: socketcan, pcan, slcan, virtual, udp_multicast …
    bitrate: int = 1_000_000        # bit/s; sets the bus-time figures, and the adapter's rate where it takes one
    host_id: int = 0                # the arbitration id the motors reply on (the firmware's CAN_MASTER)
    # udp_multicast only (the emulator on this host): one port per bus, since Linux delivers a group's datagrams
    # to every socket bound to the port; hop limit 0 keeps the frames on this host.
    udp_port: int = 43113
    udp_hop_limit: int = 0

    def __post_init__(self) -> None:
        require(bool(self.channel), "channel", "a non-empty channel", self.channel)
        require(self.bitrate in BITRATES, "bitrate", f"one of {list(BITRATES)}", self.bitrate)
        require(0 <= self.host_id <= MAX_STANDARD_ID, "host_id", "a standard 11-bit id 0..0x7FF", self.host_id)
        require(1024 <= self.udp_port <= 65535, "udp_port", "1024..65535", self.udp_port)
        require(0 <= self.udp_hop_limit <= 255, "udp_hop_limit", "0..255", self.udp_hop_limit)


@dataclass(frozen=True, slots=True)
class MotorConfig:
    """One actuator, keyed by the URDF name of the joint it drives.

    Joint side and motor side: q = direction * p / gear_ratio + zero_offset_rad, dq = direction * v / gear_ratio,
    tau = direction * t * gear_ratio; gains scale by gear_ratio squared.
    """

    bus: str                        # a key of [can.buses]
    can_id: int                     # the motor's standard id, 1..255 (replies name it in one byte)
    actuator: str                   # a key of hw_bridge.mit_codec.ACTUATORS or of [can.actuators]
    direction: int                  # +1 or -1: the motor's positive sense against the joint's
    torque_limit_nm: float          # joint side: the host never asks for more (|tau_ff|, kp x position error)
    gear_ratio: float = 1.0         # motor output turns per joint turn (a belt or linkage after the actuator)
    zero_offset_rad: float = 0.0    # the joint angle at which the motor reads 0 (its calibration)
    # The positions, joint side, rad, at which start-up accepts the motor; none: the URDF limits widened by
    # [can] startup_margin_rad.
    startup_range_rad: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        require(1 <= self.can_id <= 0xFF, "can_id", "1..255 (replies carry the id in one byte)", self.can_id)
        require(self.direction in (1, -1), "direction", "+1 or -1", self.direction)
        require(math.isfinite(self.gear_ratio) and self.gear_ratio > 0, "gear_ratio", "a finite ratio > 0",
                self.gear_ratio)
        require(math.isfinite(self.zero_offset_rad), "zero_offset_rad", "a finite angle", self.zero_offset_rad)
        require(math.isfinite(self.torque_limit_nm) and self.torque_limit_nm > 0, "torque_limit_nm",
                "a finite torque > 0 N·m", self.torque_limit_nm)
        if self.startup_range_rad is not None:
            lo, hi = self.startup_range_rad
            require(lo < hi, "startup_range_rad", "[low, high] with low < high", list(self.startup_range_rad))


@dataclass(frozen=True, slots=True)
class CanConfig:
    buses: dict[str, CanBusConfig]
    motors: dict[str, MotorConfig]
    imu: ImuConfig                    # [can.imu]: where the IMU reading comes from (hw_bridge/imu_config.py)
    actuators: dict[str, MitLimits] = field(default_factory=dict)   # ranges of models the kit does not list
    # Per tick, read() asks every motor for its state (a repeat of its last command) and waits this long for the
    # replies; a motor whose reply is missing or later than this on `missed_replies` consecutive ticks is a fault.
    reply_timeout_s: float = 0.003
    missed_replies: int = 2
    # The daemon polls this long before each tick (CanBridge.prefetch), so that the tick finds the replies in and
    # its commands leave sooner; 0: read() polls at the tick and waits for the round trip.
    poll_lead_s: float = 0.0
    startup_margin_rad: float = 0.1   # start-up accepts positions this far outside the URDF limits
    startup_attempts: int = 3         # probes per motor before start-up refuses a silent one
    shutdown_damping_s: float = 1.0   # close(): damp this long (kp 0, the robot's [damp] kd), then exit motor mode
    # Each motor's firmware goes limp after this long without a frame (what the emulator does; set it on the
    # real motors to match). The bridge keeps commanding every tick, so only a stalled host reaches it.
    firmware_timeout_s: float = 0.1

    def __post_init__(self) -> None:
        require(bool(self.buses), "buses", "at least one bus in [can.buses]", self.buses)
        require(bool(self.motors), "motors", "one motor per joint in [can.motors]", self.motors)
        require(0 < self.reply_timeout_s <= 0.01, "reply_timeout_s", "0 < s <= 0.01 (a tick is 0.02 s)",
                self.reply_timeout_s)
        require(0 <= self.poll_lead_s <= 0.01, "poll_lead_s", "0 <= s <= 0.01 (a tick is 0.02 s)", self.poll_lead_s)
        require(self.missed_replies >= 1, "missed_replies", ">= 1 consecutive ticks", self.missed_replies)
        require(0 <= self.startup_margin_rad <= 0.5, "startup_margin_rad", "0..0.5 rad", self.startup_margin_rad)
        # each probe waits out the reply timeout: a thousand is minutes of start-up, a billion is months
        require(1 <= self.startup_attempts <= 100, "startup_attempts", "1 to 100", self.startup_attempts)
        require(0 <= self.shutdown_damping_s <= 10, "shutdown_damping_s", "0..10 s", self.shutdown_damping_s)
        require(self.firmware_timeout_s > 0, "firmware_timeout_s", "> 0 s", self.firmware_timeout_s)
        clash = sorted(set(self.actuators) & set(ACTUATORS))
        require(not clash, "actuators", f"new names, not the built-in {sorted(ACTUATORS)}", clash)
        ports: dict[int, str] = {}
        for name, b in self.buses.items():
            if b.interface == "udp_multicast" and ports.setdefault(b.udp_port, name) != name:
                raise ValueError(f"buses.{name}.udp_port: expected a port no other bus uses, got {b.udp_port} "
                                 f"(also {ports[b.udp_port]})")
        ids: dict[tuple[str, int], str] = {}
        for joint, m in self.motors.items():
            if m.bus not in self.buses:
                raise ValueError(f"motors.{joint}.bus: expected one of {sorted(self.buses)}, got {m.bus!r}")
            if m.actuator not in self.limits_table:
                raise ValueError(f"motors.{joint}.actuator: expected one of {sorted(self.limits_table)}, "
                                 f"got {m.actuator!r}")
            other = ids.setdefault((m.bus, m.can_id), joint)
            if other != joint:
                raise ValueError(f"motors.{joint}.can_id: expected an id unique on bus {m.bus!r}, got {m.can_id} "
                                 f"(also {other})")
            if m.can_id == self.buses[m.bus].host_id:
                raise ValueError(f"motors.{joint}.can_id: expected an id other than bus {m.bus!r}'s host_id, "
                                 f"got {m.can_id}")
            cap = self.limits(joint).t_max * m.gear_ratio
            if m.torque_limit_nm > cap + 1e-9:
                raise ValueError(f"motors.{joint}.torque_limit_nm: expected <= {cap:g} N·m (the {m.actuator}'s "
                                 f"±{self.limits(joint).t_max:g} N·m x gear_ratio {m.gear_ratio:g}), "
                                 f"got {m.torque_limit_nm:g}")

    @property
    def limits_table(self) -> dict[str, MitLimits]:
        return {**ACTUATORS, **self.actuators}

    def limits(self, joint: str) -> MitLimits:
        return self.limits_table[self.motors[joint].actuator]


def check_against_robot(can: CanConfig, joint_names: tuple[str, ...], lower_rad: np.ndarray, upper_rad: np.ndarray,
                        effort_nm: np.ndarray, where: str) -> None:
    """One motor per URDF joint; each joint's travel must fit its actuator's position range, its torque cap
    its URDF effort limit. `lower_rad`, `upper_rad`, `effort_nm` follow `joint_names` (the URDF's)."""
    missing = [j for j in joint_names if j not in can.motors]
    extra = [j for j in can.motors if j not in joint_names]
    if missing or extra:
        raise ConfigError(f"{where} [can.motors]: expected one motor per URDF joint {list(joint_names)}; "
                          f"missing {missing}, not URDF joints {extra}")
    for i, joint in enumerate(joint_names):
        m, lim = can.motors[joint], can.limits(joint)
        key = f"{where} [can.motors.{joint}]"
        travel = np.array([lower_rad[i], upper_rad[i]])
        if np.all(np.isfinite(travel)):
            motor = m.direction * (travel - m.zero_offset_rad) * m.gear_ratio
            if np.max(np.abs(motor)) > lim.p_max:
                raise ConfigError(f"{key}: the joint's URDF travel [{travel[0]:.3f}, {travel[1]:.3f}] rad is "
                                  f"[{motor.min():.2f}, {motor.max():.2f}] rad at the motor; expected it within the "
                                  f"{m.actuator}'s ±{lim.p_max:g} rad (change zero_offset_rad or gear_ratio)")
        if m.startup_range_rad is not None:   # a motor reads no further than ±p_max: beyond, it would saturate
            motor = m.direction * (np.array(m.startup_range_rad) - m.zero_offset_rad) * m.gear_ratio
            if np.max(np.abs(motor)) > lim.p_max:
                raise ConfigError(f"{key} startup_range_rad: {list(m.startup_range_rad)} rad is "
                                  f"[{motor.min():.2f}, {motor.max():.2f}] rad at the motor; expected it within the "
                                  f"{m.actuator}'s ±{lim.p_max:g} rad, which is all a motor can report")
        if m.torque_limit_nm > effort_nm[i] + 1e-9:
            raise ConfigError(f"{key} torque_limit_nm: expected <= the URDF effort limit {effort_nm[i]:g} N·m, "
                              f"got {m.torque_limit_nm:g}")


def check_gains(can: CanConfig, joint_names: Sequence[str], gains: Mapping[str, tuple[Any, Any]]) -> None:
    """Each named (kp, kd) pair, joint side (a number, or one per joint of `joint_names`), must be one the joint's
    actuator can be sent: kp_max and kd_max x gear_ratio^2. The bridge would clip the rest in silence (a damp mode
    damping less than its file says, a policy run at gains it was not trained for)."""
    for what, (kp, kd) in gains.items():
        kp, kd = (np.broadcast_to(np.asarray(v, dtype=np.float64), (len(joint_names),)) for v in (kp, kd))
        for i, joint in enumerate(joint_names):
            m, lim = can.motors[joint], can.limits(joint)
            g2 = m.gear_ratio ** 2
            for name, value, most in (("kp", kp[i], lim.kp_max * g2), ("kd", kd[i], lim.kd_max * g2)):
                if value > most + 1e-9:
                    raise ConfigError(f"{what} {name} {value:g} on {joint}: expected <= {most:g}, the most its "
                                      f"actuator {m.actuator!r} takes ({name}_max {getattr(lim, name + '_max'):g} x "
                                      f"gear_ratio {m.gear_ratio:g} squared); the bridge would clip it")


def startup_range(can: CanConfig, joint: str, lower_rad: float, upper_rad: float) -> tuple[float, float]:
    """The joint-side positions at which start-up accepts `joint`'s motor."""
    own = can.motors[joint].startup_range_rad
    if own is not None:
        return own
    return lower_rad - can.startup_margin_rad, upper_rad + can.startup_margin_rad
