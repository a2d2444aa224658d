"""Message types on the bus. Every message carries `t` (s, clock in use) and `tick`.

Conventions: quaternions (w, x, y, z); `_body` is the base frame, `_world` the world frame;
per-joint arrays are ordered by the message's own `joint_names`, never by an assumed order;
per-foot arrays by the message's `foot_names`. Angles in rad, forces in N, torques in N·m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np

from bus.records import Shape, require

Vec3 = Annotated[np.ndarray, Shape(3)]
Quat = Annotated[np.ndarray, Shape(4)]
PerJoint = Annotated[np.ndarray, Shape("joint_names")]
PerFootBool = Annotated[np.ndarray, Shape("foot_names", dtype=np.bool_)]
PerFoot = Annotated[np.ndarray, Shape("foot_names")]
PerFootVec3 = Annotated[np.ndarray, Shape(4, 3)]
AnyLength = Annotated[np.ndarray, Shape("*")]   # a dimension that names no sibling field is free

Mode = Literal["idle", "stand", "walk", "damp"]


def _doc(text: str) -> dict:
    return {"doc": text}


@dataclass(frozen=True, slots=True)
class Message:
    """Fields every message has."""

    t: float = field(metadata=_doc("time in s, from the clock in use"))
    tick: int = field(metadata=_doc("tick counter of the sender"))


@dataclass(frozen=True, slots=True)
class SensorFrame(Message):
    """What the robot measures: IMU and joint encoders/torques."""

    imu_quat: Quat = field(metadata=_doc("IMU orientation in the world, (w, x, y, z)"))
    gyro: Vec3 = field(metadata=_doc("angular rate in the IMU (base) frame, rad/s"))
    accel: Vec3 = field(metadata=_doc("specific force in the IMU (base) frame, m/s^2 (+9.81 z at rest)"))
    joint_names: tuple[str, ...] = field(metadata=_doc("URDF joint names, order of q, dq, tau"))
    q: PerJoint = field(metadata=_doc("joint positions, rad"))
    dq: PerJoint = field(metadata=_doc("joint velocities, rad/s"))
    tau: PerJoint = field(metadata=_doc("joint torques applied, N·m"))
    command_tick: int = field(default=-1, metadata=_doc("tick of the last joint command the bridge applied (-1: none)"))
    bridge_fault: str = field(default="", metadata=_doc(
        "why the bridge is not following commands (e.g. its command timeout: damping on its own); '' when fine"))


@dataclass(frozen=True, slots=True)
class ImuSample(Message):
    """One IMU reading from an external IMU driver, already in the base frame (docs/imu.md)."""

    quat: Quat = field(metadata=_doc("orientation of the base in the world (z up), (w, x, y, z)"))
    gyro: Vec3 = field(metadata=_doc("angular rate in the base frame, rad/s"))
    accel: Vec3 = field(metadata=_doc("specific force in the base frame, m/s^2 (+9.81 z at rest)"))
    source: str = field(metadata=_doc("the driver and its device, e.g. mip:/dev/ttyACM0"))
    seq: int = field(metadata=_doc(
        "increments by one per sample from the driver's start: a gap counts samples lost, a decrease a restart"))


@dataclass(frozen=True, slots=True)
class JointCommand(Message):
    """Joint-level PD targets: tau = kp (q_des - q) + kd (dq_des - dq) + tau_ff."""

    joint_names: tuple[str, ...] = field(metadata=_doc("URDF joint names, order of the arrays"))
    q_des: PerJoint = field(metadata=_doc("target positions, rad"))
    dq_des: PerJoint = field(metadata=_doc("target velocities, rad/s"))
    kp: PerJoint = field(metadata=_doc("stiffness, N·m/rad (>= 0)"))
    kd: PerJoint = field(metadata=_doc("damping, N·m·s/rad (>= 0)"))
    tau_ff: PerJoint = field(metadata=_doc("feed-forward torque, N·m"))


@dataclass(frozen=True, slots=True)
class BaseState(Message):
    """The base state fields that ground truth and the estimate share."""

    base_pos: Vec3 = field(metadata=_doc("base position in the world, m"))
    base_quat: Quat = field(metadata=_doc("base orientation, (w, x, y, z)"))
    base_lin_vel_world: Vec3 = field(metadata=_doc("m/s, world frame"))
    base_lin_vel_body: Vec3 = field(metadata=_doc("m/s, base frame (what the policy observes)"))
    base_ang_vel_body: Vec3 = field(metadata=_doc("rad/s, base frame"))
    foot_names: tuple[str, ...] = field(metadata=_doc("foot links, order of foot_contact"))
    foot_contact: PerFootBool = field(metadata=_doc("foot in stance (truth: touches the ground)"))


@dataclass(frozen=True, slots=True)
class GroundTruth(BaseState):
    """The simulator's true base state and contacts (sim only)."""

    base_contact: bool = field(metadata=_doc("trunk touches the ground"))


@dataclass(frozen=True, slots=True)
class StateEstimate(BaseState):
    """The estimated base state, as the policy observes it, with the estimator's health."""

    estimator: str = field(metadata=_doc("which estimator produced this: truth, ekf"))
    healthy: bool = field(metadata=_doc("false when the estimator has diverged"))
    nis: float = field(metadata=_doc("normalised innovation squared of the last update (sum over its dimensions)"))
    nis_mean: float = field(metadata=_doc("running mean of NIS per measurement dimension, about 1 when consistent"))
    gated: int = field(metadata=_doc("measurement blocks (a foot, the attitude) refused by the gate this tick"))
    rejected: int = field(metadata=_doc("non-finite inputs refused since the start"))
    foot_force: PerFoot = field(metadata=_doc("vertical ground force on each foot from joint torques, N (truth: nan)"))
    velocity_std: Vec3 = field(metadata=_doc("standard deviation of base_lin_vel_world, m/s (truth: 0)"))
    gyro_bias: Vec3 = field(metadata=_doc("estimated gyro bias, rad/s, base frame"))
    accel_bias: Vec3 = field(metadata=_doc("estimated accelerometer bias, m/s^2, base frame"))


@dataclass(frozen=True, slots=True)
class TwistCommand(Message):
    """The operator's velocity command in the base frame."""

    vx: float = field(metadata=_doc("forward, m/s"))
    vy: float = field(metadata=_doc("left, m/s"))
    wz: float = field(metadata=_doc("yaw rate, rad/s"))
    source: str = field(default="", metadata=_doc("who sends it (console id, script name)"))

    def __post_init__(self) -> None:
        # JSON's null decodes to NaN (a sensor's missing value); as a command it means nothing, and walked on it
        # would reach the policy: refused, so the daemon's inbox counts and drops it and keeps the last twist.
        require(all(math.isfinite(v) for v in (self.vx, self.vy, self.wz)), "vx, vy, wz", "finite numbers",
                (self.vx, self.vy, self.wz))


@dataclass(frozen=True, slots=True)
class ModeRequest(Message):
    """Ask the daemon for a mode; `reset` is the only way out of damp."""

    mode: Literal["idle", "stand", "walk", "damp", "reset"] = field(metadata=_doc("the mode asked for"))
    source: str = field(default="", metadata=_doc("who asks (console id, script name)"))


@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    """The operator console's liveness signal."""

    source: str = field(metadata=_doc("console id"))
    seq: int = field(metadata=_doc("increments by one per heartbeat"))


@dataclass(frozen=True, slots=True)
class OperatorRequest(Message):
    """A console asks to take or give up control, or to arm or disarm the attack."""

    action: Literal["claim", "take_over", "release", "arm_attack", "disarm_attack"] = field(metadata=_doc(
        "claim: become the operator if none is; take_over: become it even if another console is (an event); "
        "release: give control up; arm_attack / disarm_attack: attacks apply only while armed"))
    source: str = field(metadata=_doc("console id"))


@dataclass(frozen=True, slots=True)
class Status(Message):
    """The daemon's state, once per tick."""

    mode: Mode = field(metadata=_doc("current mode"))
    loop_rate_hz: float = field(metadata=_doc("1 / the last period"))
    period_error_ms: float = field(metadata=_doc("this tick's |period - nominal|, ms"))
    compute_ms: float = field(metadata=_doc("this tick's compute time, ms"))
    missed_deadlines: int = field(metadata=_doc("deadlines skipped since start"))
    tilt_rad: float = field(metadata=_doc("angle between base z and world z, from the estimate"))
    estimator_healthy: bool = field(metadata=_doc("the estimate's health flag"))
    attack_armed: bool = field(metadata=_doc("an attack is armed by the operator"))
    trip_rule: str = field(default="", metadata=_doc("the rule that latched damp, if any"))
    operator: str = field(default="", metadata=_doc("the console in charge ('' none: any sender commands)"))
    watchdog: bool = field(default=True, metadata=_doc("the watchdog's rules are on (off: sim comparison runs)"))
    twist: Vec3 = field(default_factory=lambda: np.full(3, np.nan), metadata=_doc(
        "the operator's twist the daemon follows (the operator's on the bus, else run --twist), before the policy's "
        "command ranges and any attack, vx vy wz (nan from daemons before this field)"))


@dataclass(frozen=True, slots=True)
class TickRecord(Message):
    """What the daemon computed in one tick, beside what it published (logged runs only)."""

    mode: Mode = field(metadata=_doc("the mode at the end of the tick"))
    command: Vec3 = field(metadata=_doc("the twist the policy was given (after its command ranges), vx vy wz"))
    observation: AnyLength = field(metadata=_doc("the policy's input, as its contract orders it ([] outside walk)"))
    action: AnyLength = field(metadata=_doc("the policy's output after the contract's clip ([] outside walk)"))
    watchdog: bool = field(metadata=_doc("the watchdog's rules are on"))
    trip_rule: str = field(metadata=_doc("the rule that latched damp, if any"))
    compute_ms: float = field(metadata=_doc("the previous tick's compute time, ms"))
    attack_proposed: AnyLength = field(metadata=_doc(
        "the attack proposed this tick, before the envelope: command (3), orientation error (3), base force (3), "
        "foot forces (feet x 3); [] when none"))
    attack_clamped: int = field(metadata=_doc("ticks whose proposal the envelope clamped to its range, so far"))
    attack_rate_limited: int = field(metadata=_doc("ticks whose proposal the envelope rate-limited, so far"))


@dataclass(frozen=True, slots=True)
class Event(Message):
    """Something that happened: a mode change, a trip, a reset, an attack, a marker."""

    kind: Literal["mode", "trip", "reset", "attack", "marker", "refused", "fault", "fall", "operator"] = field(
        metadata=_doc("trip: a watchdog rule latched damp; operator: claim, takeover, release; attack: armed, "
                      "disarmed; fall: seen in ground truth (sim)"))
    rule: str = field(default="", metadata=_doc("trip: the watchdog rule; mode: the new mode; refused: what"))
    value: float = field(default=0.0, metadata=_doc("the measured value that tripped"))
    threshold: float = field(default=0.0, metadata=_doc("the threshold it crossed"))
    detail: str = field(default="", metadata=_doc("human-readable cause"))


@dataclass(frozen=True, slots=True)
class AttackFrame(Message):
    """An attack across the three spaces; `foot_forces` rows follow the robot's foot order."""

    armed: bool = field(metadata=_doc("attacks apply only while armed by the operator"))
    command: Vec3 = field(metadata=_doc("twist offset (vx m/s, vy m/s, wz rad/s)"))
    orientation_error: Vec3 = field(metadata=_doc("roll, pitch, yaw error added to the observed orientation, rad"))
    base_force: Vec3 = field(metadata=_doc("force on the base, world frame, N"))
    foot_forces: PerFootVec3 = field(metadata=_doc("force on each foot, world frame, N"))


@dataclass(frozen=True, slots=True)
class Perturbation(Message):
    """An external wrench on a named body (sim only), held until replaced."""

    body: str = field(metadata=_doc("MuJoCo body name, e.g. trunk"))
    force: Vec3 = field(metadata=_doc("world frame, N"))
    torque: Vec3 = field(metadata=_doc("world frame, N·m"))

    def __post_init__(self) -> None:
        # a non-finite wrench would turn the simulation's state to NaN: dropped at the inbox instead
        require(bool(np.all(np.isfinite(self.force)) and np.all(np.isfinite(self.torque))), "force, torque",
                "finite numbers", (np.asarray(self.force).tolist(), np.asarray(self.torque).tolist()))
