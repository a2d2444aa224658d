"""Run and robot configuration: TOML files built into frozen dataclasses, checked at load.

A run config (`configs/a1_sim.toml`) names its robot file (`configs/robots/a1.toml`);
paths inside a file are relative to that file. Nothing comes from the environment.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from attacker.envelope import EnvelopeConfig
from bus.errors import ConfigError
from bus.records import build, load_toml, require
from bus.zenoh_transport import ZenohConfig
from deploy.watchdog import WatchdogConfig
from estimator.leg_odometry import EstimatorConfig
from hw_bridge.config import CanConfig, check_against_robot, check_gains
from sim_bridge.bridge import SimConfig
from sim_bridge.imu import ImuNoise
from sim_bridge.model import ModelSpec


@dataclass(frozen=True, slots=True)
class StandConfig:
    kp: float = 60.0       # N·m/rad; stiffer than the policy's so the stand holds its height
    kd: float = 2.0        # N·m·s/rad
    ramp_s: float = 2.0    # time to ramp from the current pose to the default pose

    def __post_init__(self) -> None:
        if not (0 <= self.kp <= 500 and 0 <= self.kd <= 50 and 0 < self.ramp_s <= 30):
            raise ValueError(f"expected 0 <= kp <= 500, 0 <= kd <= 50, 0 < ramp_s <= 30, got {self}")


@dataclass(frozen=True, slots=True)
class DampConfig:
    kd: float = 2.0        # N·m·s/rad with kp 0: the robot sinks slowly instead of falling limp

    def __post_init__(self) -> None:
        if not 0 < self.kd <= 50:
            raise ValueError(f"kd: expected 0 < kd <= 50 (damping needs kd > 0), got {self.kd}")


@dataclass(frozen=True, slots=True)
class SimSection:
    """The robot file's [sim] table: SimConfig less the spawn pose (the default pose)."""

    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    joint_pos_noise_std: float = 0.0
    joint_vel_noise_std: float = 0.0
    command_timeout_s: float = 0.1
    timeout_damping_kd: float = 2.0

    def __post_init__(self) -> None:
        # checked at load by the simulator's own rules, not first when a bridge is built (a traceback then)
        SimConfig(initial_joint_angles={}, imu_noise=self.imu_noise, joint_pos_noise_std=self.joint_pos_noise_std,
                  joint_vel_noise_std=self.joint_vel_noise_std, command_timeout_s=self.command_timeout_s,
                  timeout_damping_kd=self.timeout_damping_kd)


@dataclass(frozen=True, slots=True)
class MirrorConfig:
    """The robot's left-right mirror across its sagittal plane, for symmetric training (docs/training.md).

    A joint's mirror image is its counterpart on the other side; joints rotating about the forward axis (hip
    abduction) also change sign there. Joints on the mid-plane would be their own counterpart.
    """

    counterpart: dict[str, str]   # every joint -> the joint that mirrors it
    negated: tuple[str, ...]      # joints whose angle changes sign in the mirror


@dataclass(frozen=True, slots=True)
class RobotConfig:
    name: str
    joint_names: tuple[str, ...]
    foot_names: tuple[str, ...]
    default_joint_angles: dict[str, float]
    model: ModelSpec
    # The largest horizontal push on the base the robot is built to take, N (the paper's 100 N for ANYmal C;
    # the same acceleration on the A1 is 25 N). Training pushes, push trials and attack envelopes use it.
    max_push_force_n: float
    estimator: EstimatorConfig     # the ekf estimator's contact thresholds, noise model and health limits
    stand: StandConfig = field(default_factory=StandConfig)
    damp: DampConfig = field(default_factory=DampConfig)
    sim: SimSection = field(default_factory=SimSection)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)  # the rules' thresholds (docs/safety.md)
    attack: EnvelopeConfig = field(default_factory=EnvelopeConfig)     # the attack envelope (docs/attacks.md)
    fall_tilt_deg: float = 60.0
    mirror: MirrorConfig | None = None  # None: the robot cannot be trained with symmetry

    def __post_init__(self) -> None:
        if len(set(self.joint_names)) != len(self.joint_names):
            raise ValueError(f"joint_names: duplicates in {list(self.joint_names)}")
        missing = [j for j in self.joint_names if j not in self.default_joint_angles]
        extra = [j for j in self.default_joint_angles if j not in self.joint_names]
        if missing or extra:
            raise ValueError(f"default_joint_angles: missing {missing}, not robot joints {extra}")
        if tuple(self.foot_names) != tuple(self.model.foot_links):
            raise ValueError(f"foot_names {list(self.foot_names)} must equal model.foot_links")
        if len(set(self.foot_names)) != len(self.foot_names):
            raise ValueError(f"foot_names: duplicates in {list(self.foot_names)}")
        if not self.max_push_force_n >= 0:
            raise ValueError(f"max_push_force_n: expected >= 0 N, got {self.max_push_force_n}")
        if not 0 < self.fall_tilt_deg < 180:
            raise ValueError(f"fall_tilt_deg: expected in (0, 180), got {self.fall_tilt_deg}")
        if self.mirror is not None:
            self._check_mirror(self.mirror)

    def _check_mirror(self, m: MirrorConfig) -> None:
        joints, c = set(self.joint_names), m.counterpart
        if set(c) != joints or not set(c.values()) <= joints:
            raise ValueError(f"mirror.counterpart: expected every joint of {list(self.joint_names)} once as a key "
                             f"and a joint as its value, got {c}")
        if bad := [j for j in c if c[c[j]] != j]:
            raise ValueError(f"mirror.counterpart: a joint's counterpart must have it as its own; not so for {bad}")
        if bad := [j for j in m.negated if j not in joints or c[j] not in m.negated]:
            raise ValueError(f"mirror.negated: expected joints whose counterparts are negated too, got {bad}")
        q0 = self.default_joint_angles
        sign = {j: -1.0 if j in m.negated else 1.0 for j in joints}
        if bad := [j for j in joints if abs(q0[c[j]] - sign[j] * q0[j]) > 1e-9]:
            raise ValueError(f"mirror: the default pose is not its own mirror image at {bad} "
                             f"(default_joint_angles {[q0[j] for j in bad]}, counterparts' {[q0[c[j]] for j in bad]})")

    def sim_config(self) -> SimConfig:
        s = self.sim
        return SimConfig(
            initial_joint_angles=dict(self.default_joint_angles), imu_noise=s.imu_noise,
            joint_pos_noise_std=s.joint_pos_noise_std, joint_vel_noise_std=s.joint_vel_noise_std,
            command_timeout_s=s.command_timeout_s, timeout_damping_kd=s.timeout_damping_kd,
        )

    @property
    def fall_tilt_rad(self) -> float:
        return math.radians(self.fall_tilt_deg)


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    control_period_s: float = 0.02
    # "ekf": IMU + leg odometry (what a real robot has); "truth": the simulator's state (sim bridges only)
    estimator: Literal["ekf", "truth"] = "ekf"
    policy: str = ""       # contract file, relative to the run config; "" = no policy (stand only)
    # Real-time runs: SCHED_FIFO priority of the tick thread (1..99), as ros2_control's node asks for
    # (50); 0 keeps normal scheduling. Needs root or CAP_SYS_NICE: without, a warning and normal scheduling.
    realtime_priority: int = 50
    # "off" only for comparison runs in simulation (let it fall): a hardware bridge refuses it. The e-stop,
    # exceptions and non-finite values still damp with it off.
    watchdog: Literal["on", "off"] = "on"

    def __post_init__(self) -> None:
        if not 0.001 <= self.control_period_s <= 0.1:
            raise ValueError(f"control_period_s: expected 0.001..0.1 s, got {self.control_period_s}")
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority: expected 0 (off) or 1..99, got {self.realtime_priority}")


@dataclass(frozen=True, slots=True)
class BridgeConfig:
    kind: Literal["mujoco", "can"] = "mujoco"   # "can": MIT-mode actuators on CAN, the [can] section (hardware.md)
    # real time: "separate" talks to `locokit sim` over the bus; "inline" runs it in the daemon (a "can" bridge
    # is always in the daemon's process)
    process: Literal["separate", "inline"] = "separate"


@dataclass(frozen=True, slots=True)
class BusConfig:
    kind: Literal["zenoh"] = "zenoh"   # between processes; lockstep runs are always in-process
    daemon: ZenohConfig = field(default_factory=lambda: ZenohConfig(listen=("tcp/127.0.0.1:7447",)))
    # The sim also listens (any port) so that gossip can introduce other peers, e.g. a console, to it.
    sim: ZenohConfig = field(default_factory=lambda: ZenohConfig(listen=("tcp/127.0.0.1:0",),
                                                                 connect=("tcp/127.0.0.1:7447",)))
    # The operator console (`locokit console`), on the robot or over SSH: it needs only the daemon.
    console: ZenohConfig = field(default_factory=lambda: ZenohConfig(connect=("tcp/127.0.0.1:7447",)))
    # `locokit record`: it listens too, so gossip introduces it to the sim and the consoles (their own topics).
    recorder: ZenohConfig = field(default_factory=lambda: ZenohConfig(listen=("tcp/127.0.0.1:0",),
                                                                      connect=("tcp/127.0.0.1:7447",)))


@dataclass(frozen=True, slots=True)
class RunConfig:
    path: Path
    robot_file: Path
    robot_id: str
    robot: RobotConfig
    daemon: DaemonConfig
    bridge: BridgeConfig
    bus: BusConfig
    can: CanConfig | None = None    # [can]: buses and motors of the CAN bridge and its emulator

    @property
    def policy_path(self) -> Path | None:
        return (self.path.parent / self.daemon.policy).resolve() if self.daemon.policy else None

    def resolved(self) -> dict[str, Any]:
        """The whole resolved config as plain data (written into logs)."""
        return _plain(dataclasses.asdict(self))


@dataclass(frozen=True, slots=True)
class _RunFile:
    robot: str
    robot_id: str
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    bridge: BridgeConfig = field(default_factory=BridgeConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    can: CanConfig | None = None

    def __post_init__(self) -> None:
        # checked here, with the file named, rather than first when a bus key is made from it
        require(bool(self.robot_id) and "/" not in self.robot_id and "*" not in self.robot_id, "robot_id",
                "a non-empty name without '/' or '*' (bus keys are locokit/<robot_id>/<topic>)", self.robot_id)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def load_robot_config(path: Path) -> RobotConfig:
    return build(RobotConfig, load_toml(path, "robot file"), str(path))


SIM_BRIDGES = ("mujoco",)   # bridge kinds with no real robot behind them


def _check_can(run: _RunFile, robot: RobotConfig, path: Path) -> None:
    """A CAN bridge has a robot behind it: it needs a [can] section and has no ground truth."""
    if run.can is None:
        raise ConfigError(f"{path}: [bridge] kind = \"can\" needs a [can] section (buses, motors; docs/hardware.md)")
    if run.daemon.estimator == "truth":
        raise ConfigError(f'{path} [daemon] estimator: expected "ekf" with the can bridge (a robot has no ground '
                          f'truth), got "truth"')
    can, period = run.can, run.daemon.control_period_s
    # [can]'s own bounds (0.01 s) are half the 50 Hz tick; a faster tick scales them, as the poll and its replies
    # must fit in it. The motors' own timeout must outlast a tick, or they go limp between the daemon's commands.
    for name in ("reply_timeout_s", "poll_lead_s"):
        if not getattr(can, name) <= period / 2:
            raise ConfigError(f"{path} [can] {name}: expected at most half the control period ({period / 2:g} s), "
                              f"got {getattr(can, name):g} s")
    if not can.firmware_timeout_s > period:
        raise ConfigError(f"{path} [can] firmware_timeout_s: expected longer than the control period ({period:g} s), "
                          f"got {can.firmware_timeout_s:g} s")


def _check_can_fits(run: _RunFile, robot: RobotConfig, path: Path) -> None:
    """A [can] section must fit the robot's URDF, whichever bridge runs (`locokit emulate-can` reads it too)."""
    from estimator.kinematics import urdf_joint_limits
    from sim_bridge.model import urdf_path

    m = robot.model
    lower, upper, effort = urdf_joint_limits(urdf_path(m.urdf_package, m.urdf_file), robot.joint_names)
    check_against_robot(run.can, robot.joint_names, lower, upper, effort, str(path))
    where = f"{path} (robot file {run.robot})"
    check_gains(run.can, robot.joint_names, {f"{where} [stand]": (robot.stand.kp, robot.stand.kd),
                                             f"{where} [damp]": (0.0, robot.damp.kd)})


def load_run_config(path: Path | str, *, policy: str | None = None, estimator: str | None = None,
                    watchdog: str | None = None, attack_scale: float | None = None) -> RunConfig:
    """Load a run config and its robot file; CLI overrides make a new, re-validated object."""
    path = Path(path).resolve()
    run = build(_RunFile, load_toml(path, "run config"), str(path))
    if policy is not None:
        run = dataclasses.replace(run, daemon=dataclasses.replace(run.daemon, policy=str(Path(policy).resolve())))
    if estimator is not None:
        if estimator not in ("ekf", "truth"):
            raise ConfigError(f"--estimator: expected ekf or truth, got {estimator!r}")
        run = dataclasses.replace(run, daemon=dataclasses.replace(run.daemon, estimator=estimator))
    if watchdog is not None:
        if watchdog not in ("on", "off"):
            raise ConfigError(f"--watchdog: expected on or off, got {watchdog!r}")
        run = dataclasses.replace(run, daemon=dataclasses.replace(run.daemon, watchdog=watchdog))
    if run.daemon.watchdog == "off" and run.bridge.kind not in SIM_BRIDGES:
        raise ConfigError(f"{path}: watchdog off is for simulation only; the {run.bridge.kind} bridge refuses it")
    robot_file = (path.parent / run.robot).resolve()
    robot = load_robot_config(robot_file)
    period, dt = run.daemon.control_period_s, robot.model.physics_dt_s
    if not (period >= dt and abs(period / dt - round(period / dt)) < 1e-6):
        raise ConfigError(f"{path} [daemon] control_period_s: expected a whole number (>= 1) of the robot's physics "
                          f"steps ({robot_file} model.physics_dt_s = {dt:g} s), got {period:g} s")
    max_dt = robot.estimator.health.max_dt_s
    if max_dt < period:   # every tick's step would be cut short: the gate timeout and NIS window never fill
        raise ConfigError(f"{robot_file} [estimator.health] max_dt_s = {max_dt:g}: expected at least the control "
                          f"period ({path} [daemon] control_period_s = {period:g} s)")
    if attack_scale is not None:
        if not attack_scale >= 0:
            raise ConfigError(f"--attack-scale: expected >= 0, got {attack_scale}")
        if attack_scale > 1.0 and run.bridge.kind not in SIM_BRIDGES:
            raise ConfigError(f"{path}: --attack-scale above 1 exceeds the robot's envelope: simulation only; "
                              f"the {run.bridge.kind} bridge refuses it")
        try:
            robot = dataclasses.replace(robot, attack=robot.attack.scaled(attack_scale))
        except ValueError as exc:
            raise ConfigError(f"--attack-scale: {exc}") from None
    if run.bridge.kind == "can":
        _check_can(run, robot, path)
    if run.can is not None:
        _check_can_fits(run, robot, path)
    cfg = RunConfig(path=path, robot_file=robot_file, robot_id=run.robot_id, robot=robot,
                    daemon=run.daemon, bridge=run.bridge, bus=run.bus, can=run.can)
    if cfg.policy_path is not None and not cfg.policy_path.is_file():
        where = "--policy" if policy is not None else f"{path} [daemon] policy"
        found = "is a folder; expected its policy.toml" if cfg.policy_path.is_dir() else "is no such contract file"
        raise ConfigError(f"{where}: {cfg.policy_path} {found}")
    return cfg
