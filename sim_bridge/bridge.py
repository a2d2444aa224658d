"""The MuJoCo bridge: physics with the joint PD at the physics rate, sensors, wrenches, truth.

Lifecycle as ros2_control's: `open()` resets the robot and makes `read()` valid; `activate()`
makes `write()` accepted. Physics advances only through `advance_to(t)`, called by whoever
owns time (the lockstep clock, or the real-time sim process).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from bus.errors import BridgeError
from bus.joint_order import JointOrder
from bus.messages import GroundTruth, JointCommand, SensorFrame
from sim_bridge.imu import ImuModel, ImuNoise
from sim_bridge.model import BuiltModel
from sim_bridge.pd import pd_torque


@dataclass(frozen=True, slots=True)
class SimConfig:
    """How the simulated robot behaves beyond its model."""

    initial_joint_angles: dict[str, float]   # rad, by URDF joint name; the spawn pose
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    joint_pos_noise_std: float = 0.0         # rad, encoder noise
    joint_vel_noise_std: float = 0.0         # rad/s
    command_timeout_s: float = 0.1           # no command for this long -> damp on its own
    timeout_damping_kd: float = 2.0          # N·m·s/rad, the self-protection damping

    def __post_init__(self) -> None:
        if not self.command_timeout_s > 0:
            raise ValueError(f"command_timeout_s: expected > 0, got {self.command_timeout_s}")
        if not self.timeout_damping_kd >= 0:
            raise ValueError(f"timeout_damping_kd: expected >= 0, got {self.timeout_damping_kd}")
        for name in ("joint_pos_noise_std", "joint_vel_noise_std"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected a standard deviation >= 0, got {getattr(self, name)}")


_COMMAND_FIELDS = ("q_des", "dq_des", "kp", "kd", "tau_ff")
_COMMAND_MAX = (1e3, 1e4, 1e5, 1e4, 1e5)   # rad, rad/s, N m/rad, N m s/rad, N m: absolute values


class MujocoBridge:
    """One simulated robot. Joint arrays in messages are keyed by URDF joint names."""

    def __init__(self, built: BuiltModel, config: SimConfig, rng: np.random.Generator) -> None:
        missing = [j for j in built.joint_names if j not in config.initial_joint_angles]
        if missing:
            raise BridgeError(f"sim initial_joint_angles: missing {missing}")
        self.built = built
        self.config = config
        self.model = built.model
        self.data = mujoco.MjData(self.model)
        self.joint_names = built.joint_names
        self._rng = rng
        self._imu = ImuModel(config.imu_noise, rng)
        self._index = {name: i for i, name in enumerate(self.joint_names)}
        self._order = JointOrder(self.joint_names)  # command joint order -> robot order
        n = len(self.joint_names)
        self._cmd = np.zeros((5, n))  # q_des, dq_des, kp, kd, tau_ff, robot joint order
        self._tau = np.zeros(n)
        self._last_cmd_time = -math.inf
        self._command_tick = -1
        self._last_read_time = 0.0
        self._steps = 0
        self._opened = False
        self._active = False
        self.timed_out = False
        self.diverged = ""
        base_geoms = set(built.base_geom_ids.tolist())
        self._foot_geom_index = {int(g): i for i, g in enumerate(built.foot_geom_ids)}
        self._foot_body_ids = self.model.geom_bodyid[built.foot_geom_ids].copy()
        self._held_wrench = np.zeros((self.model.nbody, 6))   # Perturbations, held until replaced
        self._attack_base = np.zeros(3)
        self._attack_feet = np.zeros((len(built.foot_geom_ids), 3))
        self._attack_feet_on = False
        self._base_geoms = base_geoms
        self._half_step = 0.5 * self.model.opt.timestep

    # -- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        for name, angle in self.config.initial_joint_angles.items():
            if name in self._index:
                self.data.qpos[self.built.qpos_adr[self._index[name]]] = angle
        mujoco.mj_forward(self.model, self.data)
        self._imu.reset()
        self._cmd[:] = 0.0
        self._cmd[3] = self.config.timeout_damping_kd
        self._steps = 0
        self._last_cmd_time = -math.inf
        self._command_tick = -1
        self.timed_out = False
        self.diverged = ""
        self._held_wrench[:] = 0.0
        self._attack_base[:] = 0.0
        self._attack_feet[:] = 0.0
        self._attack_feet_on = False
        self._last_read_time = self.data.time
        self._opened = True

    def activate(self) -> None:
        if not self._opened:
            raise BridgeError("mujoco bridge: activate() before open()")
        self._active = True

    def close(self) -> None:
        self._cmd[:] = 0.0
        self._cmd[3] = self.config.timeout_damping_kd
        self._active = False
        self._opened = False

    def __enter__(self) -> MujocoBridge:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- time ------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    def advance_to(self, t: float) -> None:
        """Step physics until sim time reaches `t` (to within half a physics step)."""
        dt = self.model.opt.timestep
        while self.data.time < t - 0.5 * dt and not self.diverged:
            self.step()

    def step(self) -> None:
        """One physics step with the PD law on the current command (none once the simulation diverged)."""
        if self.diverged:
            return
        d, b = self.data, self.built
        q = d.qpos[b.qpos_adr]
        dq = d.qvel[b.dof_adr]
        cmd = self._cmd
        if d.time - self._last_cmd_time > self.config.command_timeout_s:
            self.timed_out = True
            kd = np.full(len(q), self.config.timeout_damping_kd)
            self._tau = np.clip(-kd * dq, -b.effort_limit_nm, b.effort_limit_nm)
        else:
            self._tau = pd_torque(q, dq, cmd[0], cmd[1], cmd[2], cmd[3], cmd[4], b.effort_limit_nm)
        d.ctrl[b.actuator_ids] = self._tau
        if self._attack_feet_on:
            self._compose_wrenches()  # a foot force's lever arm moves with the foot
        before = d.time
        mujoco.mj_step(self.model, d)
        # MuJoCo resets the data after an instability, which sets its clock back to one step: only then (and on
        # the first step, where the clock cannot tell) are its warning counters, which cost more, worth reading.
        if (d.time < before + self._half_step or before < self._half_step) and self._instability_count():
            # MuJoCo reset the data after an instability (nan or huge accelerations): the robot it had is gone.
            # Physics stops here, and every frame says so, rather than a robot reappearing at its spawn pose.
            self.diverged = (f"the simulation diverged at t = {before:.3f} s (MuJoCo reset its state after an "
                             "instability); physics stopped")
            d.time = before
            return
        self._steps += 1

    def _instability_count(self) -> int:
        w = self.data.warning
        return sum(int(w[k].number) for k in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
                                              mujoco.mjtWarning.mjWARN_BADQPOS))

    # -- I/O -------------------------------------------------------------------------------
    def read(self) -> SensorFrame:
        if not self._opened:
            raise BridgeError("mujoco bridge: read() before open()")
        d, b = self.data, self.built
        qa, qd = b.sensor_adr["imu_quat"], b.sensor_adr["imu_gyro"]
        aa = b.sensor_adr["imu_accel"]
        dt = d.time - self._last_read_time
        self._last_read_time = d.time
        quat, gyro, accel = self._imu.measure(
            d.sensordata[qa[0] : qa[0] + 4], d.sensordata[qd[0] : qd[0] + 3], d.sensordata[aa[0] : aa[0] + 3], dt
        )
        q = d.qpos[b.qpos_adr].copy()
        dq = d.qvel[b.dof_adr].copy()
        if self.config.joint_pos_noise_std:
            q += self._rng.normal(0.0, self.config.joint_pos_noise_std, q.shape)
        if self.config.joint_vel_noise_std:
            dq += self._rng.normal(0.0, self.config.joint_vel_noise_std, dq.shape)
        return SensorFrame(
            t=float(d.time), tick=self._steps, imu_quat=quat, gyro=gyro, accel=accel,
            joint_names=self.joint_names, q=q, dq=dq, tau=self._tau.copy(), command_tick=self._command_tick,
            bridge_fault=self.fault,
        )

    @property
    def fault(self) -> str:
        """Why the bridge is not following commands ('' when it is, or before the first command)."""
        if self.diverged:
            return self.diverged
        if self.timed_out and self._command_tick >= 0:
            return (f"no joint command for {self.config.command_timeout_s * 1e3:.0f} ms: damping on its own "
                    f"(kd {self.config.timeout_damping_kd})")
        return ""

    def write(self, cmd: JointCommand) -> JointCommand:
        """Accept a command (any joint order, by name); returns it as applied, in robot order."""
        if not self._active:
            raise BridgeError("mujoco bridge: write() before activate()")
        try:
            order = self._order.indices(cmd.joint_names)
        except ValueError as exc:
            raise BridgeError(f"joint command: {exc}") from None
        # C order: each row is then a contiguous array, which the encoder takes as it is
        fields = np.ascontiguousarray(np.stack([cmd.q_des, cmd.dq_des, cmd.kp, cmd.kd, cmd.tau_ff])[:, order])
        if not np.all(np.isfinite(fields)):
            raise BridgeError("joint command: non-finite value; the bridge keeps damping")
        # Finite is not enough: kp 1e300 at q_des 1e300 overflows the PD to NaN, which MuJoCo zeroes (limp).
        # No controller sends values near these; the daemon's contract bounds its gains far below them.
        if bad := [name for name, row, most in zip(_COMMAND_FIELDS, fields, _COMMAND_MAX, strict=True)
                   if np.max(np.abs(row)) > most]:
            raise BridgeError(f"joint command: {', '.join(bad)} beyond any joint's (at most "
                              f"{', '.join(f'{n} {m:g}' for n, m in zip(_COMMAND_FIELDS, _COMMAND_MAX, strict=True))}"
                              "); the bridge keeps its last command")
        fields[2:4] = np.maximum(fields[2:4], 0.0)  # negative gains would push the robot away
        self._cmd = fields
        self._last_cmd_time = float(self.data.time)
        self._command_tick = int(cmd.tick)
        self.timed_out = False
        return JointCommand(
            t=cmd.t, tick=cmd.tick, joint_names=self.joint_names, q_des=fields[0], dq_des=fields[1],
            kp=fields[2], kd=fields[3], tau_ff=fields[4],
        )

    def ground_truth(self) -> GroundTruth:
        d = self.data
        pos = d.qpos[0:3].copy()
        quat = d.qpos[3:7].copy()
        vel_w = d.qvel[0:3].copy()
        rot = d.xmat[self.built.base_body_id].reshape(3, 3)
        foot = np.zeros(len(self.built.foot_geom_ids), dtype=bool)
        base_contact = False
        floor = self.built.floor_geom_id
        for i in range(d.ncon):
            g1, g2 = d.contact.geom[i]
            other = g2 if g1 == floor else g1 if g2 == floor else -1
            if other < 0:
                continue
            if other in self._foot_geom_index:
                foot[self._foot_geom_index[other]] = True
            elif other in self._base_geoms:
                base_contact = True
        return GroundTruth(
            t=float(d.time), tick=self._steps, base_pos=pos, base_quat=quat, base_lin_vel_world=vel_w,
            base_lin_vel_body=rot.T @ vel_w, base_ang_vel_body=d.qvel[3:6].copy(),
            foot_names=self.built.foot_names, foot_contact=foot, base_contact=bool(base_contact),
        )

    def apply_wrench(self, body: str, force_n: np.ndarray, torque_nm: np.ndarray) -> None:
        """Hold an external wrench (world frame) on a body's centre of mass until replaced."""
        body_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)
        if body_id < 0:
            names = [self.model.body(i).name for i in range(1, self.model.nbody)]
            raise BridgeError(f"perturbation body: expected one of {names}, got {body!r}")
        self._held_wrench[body_id, :3] = force_n
        self._held_wrench[body_id, 3:] = torque_nm
        self._compose_wrenches()

    def set_attack_forces(self, base_force_n: np.ndarray, foot_forces_n: np.ndarray) -> None:
        """The attack's forces (world frame), until replaced: on the base, and at each foot's contact sphere."""
        foot_forces_n = np.asarray(foot_forces_n, dtype=float)
        if foot_forces_n.shape != self._attack_feet.shape or np.shape(base_force_n) != (3,):
            raise BridgeError(f"attack forces: expected base (3,) and feet {self._attack_feet.shape}, got "
                              f"{np.shape(base_force_n)} and {foot_forces_n.shape}")
        if not (np.all(np.isfinite(base_force_n)) and np.all(np.isfinite(foot_forces_n))):
            raise BridgeError("attack forces: non-finite value")
        self._attack_base[:] = base_force_n
        self._attack_feet[:] = foot_forces_n
        self._attack_feet_on = bool(self._attack_feet.any())
        self._compose_wrenches()

    def _compose_wrenches(self) -> None:
        # xfrc_applied acts at a body's centre of mass: a foot force there needs the torque of its lever arm.
        d = self.data
        d.xfrc_applied[:] = self._held_wrench
        if self._attack_base.any():
            d.xfrc_applied[self.built.base_body_id, :3] += self._attack_base
        if self._attack_feet_on:
            for i, body in enumerate(self._foot_body_ids):
                f = self._attack_feet[i]
                arm = d.geom_xpos[self.built.foot_geom_ids[i]] - d.xipos[body]
                d.xfrc_applied[body, :3] += f
                d.xfrc_applied[body, 3:] += np.cross(arm, f)
