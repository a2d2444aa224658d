"""The legged_gym flat-ground task over `mujoco.batch.Batch`: the daemon's physics, many robots at once.

Same physics as the daemon (`build_model(spec, training=True)`: a floor contact sensor per colliding geom, and
without the IMU's sensors and the geoms that cannot collide, none of which changes the dynamics) and the same
PD law (`pd_torque`, written to the motor actuators every physics step, as `MujocoBridge.step` does).
`Batch.step(nstep=4)` cannot run Python between substeps, so each policy step is four one-substep calls with
the PD vectorised over all environments in numpy.

Arrays in and out are numpy: observations float32 (num_envs, 48), rewards float64 (num_envs,), dones bool.
Joints are in the policy's order (`joint_names`), mapped by name to the model's addresses.
Contacts come from the sensors and so describe the state one physics step before the policy step ends.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import mujoco
import numpy as np
from mujoco.batch import Batch

from bus.errors import ConfigError
from sim_bridge.model import BuiltModel, ModelSpec, build_model
from sim_bridge.pd import pd_torque
from sim_bridge.rewards import AFTER_CLIP, REWARDS, RewardInputs

_CONTACT_N = 1.0  # N: a contact counts above this force (legged_gym's threshold; 0.1 N for collisions)
_COLLISION_N = 0.1


@dataclass(frozen=True, slots=True)
class RewardScales:
    """legged_gym A1 flat scales; each is multiplied by the policy dt, 0 switches a term off."""

    tracking_lin_vel: float = 1.0
    tracking_ang_vel: float = 0.5
    lin_vel_z: float = -2.0
    ang_vel_xy: float = -0.05
    orientation: float = 0.0  # legged_gym's ANYmal C flat: -5
    torques: float = -2e-4
    dof_acc: float = -2.5e-7
    feet_air_time: float = 1.0
    collision: float = -1.0
    action_rate: float = -0.01
    dof_pos_limits: float = -10.0
    termination: float = 0.0  # legged_gym's, per fall (not time-out), added past the positive clip; 0 in A1, ANYmal C


@dataclass(frozen=True, slots=True)
class NoiseScales:
    """Uniform observation noise half-widths in physical units; multiplied by the obs scale and noise_level."""

    enabled: bool = True
    noise_level: float = 1.0
    lin_vel: float = 0.1
    ang_vel: float = 0.2
    gravity: float = 0.05
    dof_pos: float = 0.01
    dof_vel: float = 1.5


@dataclass(frozen=True, slots=True)
class TaskConfig:
    """The legged_gym A1 flat-ground task; every value explicit (ANYmal C: kp 80, kd 2, action_scale 0.5,
    torques -1e-5, dof_pos_limits 0, max_push_force_n 100)."""

    num_envs: int = 1024
    decimation: int = 4
    episode_length_s: float = 20.0
    kp: float = 20.0  # N m/rad
    kd: float = 0.5  # N m s/rad
    action_scale: float = 0.25
    clip_actions: float = 100.0
    clip_obs: float = 100.0
    lin_vel_scale: float = 2.0
    ang_vel_scale: float = 0.25
    dof_pos_scale: float = 1.0
    dof_vel_scale: float = 0.05
    command_scales: tuple[float, float, float] = (2.0, 2.0, 0.25)
    noise: NoiseScales = field(default_factory=NoiseScales)
    lin_vel_x: tuple[float, float] = (-1.0, 1.0)  # m/s
    lin_vel_y: tuple[float, float] = (-1.0, 1.0)  # m/s
    ang_vel_z: tuple[float, float] = (-1.0, 1.0)  # rad/s
    resampling_time_s: float = 10.0
    zero_command_below: float = 0.2  # m/s: a drawn xy command shorter than this becomes 0 (legged_gym's)
    rewards: RewardScales = field(default_factory=RewardScales)
    tracking_sigma: float = 0.25
    # > 0: the air time a touchdown is rewarded for is clipped here (MuJoCo Playground's threshold_max), so a
    # foot held up longer earns nothing more; 0: legged_gym's, unclipped (a 2 s hold earns three times a 1 s one)
    feet_air_time_max_s: float = 0.0
    only_positive_rewards: bool = True
    soft_dof_pos_limit: float = 0.9
    randomize_friction: bool = True
    friction_range: tuple[float, float] = (0.5, 1.25)  # the floor's, per environment, fixed at construction
    randomize_base_mass: bool = True
    added_mass_range: tuple[float, float] = (-1.0, 1.0)  # kg on the base body, per environment
    push_robots: bool = True
    push_interval_s: float = 15.0  # every environment at once, as legged_gym
    max_push_vel_xy: float = 1.0  # m/s: base xy velocity set to U(-max, max)
    # Force pushes: each environment on its own clock; a horizontal force of U(0, max) N in a random world
    # direction on the base body, held U(push_force_duration_s) seconds (from impacts to the paper's constant
    # pushes), the next one U(0.5, 1.5) x push_force_interval_s after it ends, or, with probability
    # push_force_chain, at once: the force switches with no gap, as the paper's 0.5 Hz pushes (ST2) switch.
    max_push_force_n: float = 25.0
    push_force_duration_s: tuple[float, float] = (0.2, 0.2)
    push_force_interval_s: float = 5.0
    push_force_chain: float = 0.0
    reset_base_vel: float = 0.5  # legged_gym: base linear and angular velocity U(-0.5, 0.5) at reset
    reset_joint_scale: tuple[float, float] = (0.5, 1.5)  # legged_gym: joints at the default pose x U(0.5, 1.5)
    fall_tilt_deg: float = 0.0  # > 0: an episode also ends when the base tilts beyond this (the daemon's fall); 0 off

    def __post_init__(self) -> None:
        checks = {"num_envs": self.num_envs >= 1, "decimation": self.decimation >= 1,
                  "episode_length_s": self.episode_length_s > 0, "resampling_time_s": self.resampling_time_s > 0,
                  "push_interval_s": self.push_interval_s > 0, "push_force_interval_s": self.push_force_interval_s > 0,
                  "push_force_duration_s": 0 <= self.push_force_duration_s[0] <= self.push_force_duration_s[1],
                  "push_force_chain": 0 <= self.push_force_chain <= 1,
                  "reset_joint_scale": 0 <= self.reset_joint_scale[0] <= self.reset_joint_scale[1],
                  "zero_command_below": self.zero_command_below >= 0,
                  "tracking_sigma": self.tracking_sigma > 0, "feet_air_time_max_s": self.feet_air_time_max_s >= 0,
                  "soft_dof_pos_limit": 0 < self.soft_dof_pos_limit <= 1,
                  "max_push_force_n": self.max_push_force_n >= 0, "fall_tilt_deg": 0 <= self.fall_tilt_deg < 180,
                  # the PD, clips and scales the policy is trained with; ranges the generator draws from
                  "kp": self.kp >= 0, "kd": self.kd >= 0, "action_scale": self.action_scale > 0,
                  "clip_actions": self.clip_actions > 0, "clip_obs": self.clip_obs > 0,
                  "lin_vel_x": self.lin_vel_x[0] <= self.lin_vel_x[1],
                  "lin_vel_y": self.lin_vel_y[0] <= self.lin_vel_y[1],
                  "ang_vel_z": self.ang_vel_z[0] <= self.ang_vel_z[1],
                  "friction_range": 0 < self.friction_range[0] <= self.friction_range[1],
                  "added_mass_range": self.added_mass_range[0] <= self.added_mass_range[1],
                  "max_push_vel_xy": self.max_push_vel_xy >= 0, "reset_base_vel": self.reset_base_vel >= 0}
        if bad := [k for k, ok in checks.items() if not ok]:
            raise ValueError(f"TaskConfig: out of range: {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}")


def build_training_model(spec: ModelSpec) -> tuple[BuiltModel, dict[int, int]]:
    """The daemon's physics with a floor contact sensor on every colliding robot geom, less what only the daemon
    reads (the IMU's sensors, the geoms that cannot collide): it steps bit-identically.

    Returns the built model and geom id -> sensordata address of that geom's (found, fx, fy, fz).
    """
    built = build_model(spec, training=True)
    return built, built.contact_sensor_adr


def quat_rotate_inverse(quat_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R^T v for (n, 4) unit quaternions that rotate base vectors into the world frame; v is (n, 3)."""
    w, u = quat_wxyz[:, :1], quat_wxyz[:, 1:]
    return v * (2.0 * w * w - 1.0) - 2.0 * w * np.cross(u, v) + 2.0 * u * np.sum(u * v, axis=1, keepdims=True)


def projected_gravity_batch(quat_wxyz: np.ndarray) -> np.ndarray:
    """deploy.observation.projected_gravity for (n, 4) quaternions."""
    w, x, y, z = quat_wxyz.T
    return np.stack([2.0 * (w * y - x * z), -2.0 * (y * z + w * x), 2.0 * (x * x + y * y) - 1.0], axis=1)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊗ b for (n, 4) (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)


def rpy_quat_batch(rpy: np.ndarray) -> np.ndarray:
    """(n, 4) (w, x, y, z) of ZYX roll, pitch, yaw (n, 3), as attacker.spaces.rpy_quat."""
    cr, sr = np.cos(rpy[:, 0] / 2), np.sin(rpy[:, 0] / 2)
    cp, sp = np.cos(rpy[:, 1] / 2), np.sin(rpy[:, 1] / 2)
    cy, sy = np.cos(rpy[:, 2] / 2), np.sin(rpy[:, 2] / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=1)


class BatchEnv:
    """num_envs simulated robots on the legged_gym flat-ground task; numpy arrays in and out."""

    num_obs = 48
    num_actions = 12

    def __init__(self, spec: ModelSpec, joint_names: tuple[str, ...], default_joint_angles: Mapping[str, float],
                 task: TaskConfig, seed: int, nthread: int = 2) -> None:
        self.task, self.spec = task, spec
        self.built, contact_adr = build_training_model(spec)
        b, m = self.built, self.built.model
        if sorted(joint_names) != sorted(b.joint_names):
            raise ValueError(f"joint_names: expected the model's joints {list(b.joint_names)}, got {list(joint_names)}")
        if missing := [j for j in joint_names if j not in default_joint_angles]:
            raise ValueError(f"default_joint_angles: missing {missing}")
        base_mass = float(m.body_mass[b.base_body_id])
        if task.randomize_base_mass and not base_mass + task.added_mass_range[0] > 0:
            raise ConfigError(f"[task] added_mass_range = {list(task.added_mass_range)}: expected a low end above "
                              f"-{base_mass:.3f} kg, the mass of the base link {spec.base_link!r} with what fuses "
                              "into it")
        self.joint_names = tuple(joint_names)
        perm = np.array([b.joint_names.index(j) for j in joint_names])  # policy index -> model joint index
        self._qadr, self._dadr, self._act = b.qpos_adr[perm], b.dof_adr[perm], b.actuator_ids[perm]
        self._effort = b.effort_limit_nm[perm]
        self.default_dof_pos = np.array([default_joint_angles[j] for j in joint_names])
        lim = b.joint_range_rad[perm]
        mid, half = lim.mean(axis=1), 0.5 * (lim[:, 1] - lim[:, 0]) * task.soft_dof_pos_limit
        self.soft_dof_limits = np.stack([mid - half, mid + half], axis=1)
        feet, base = [int(g) for g in b.foot_geom_ids], [int(g) for g in b.base_geom_ids]
        # legged_gym penalises thigh/calf (A1) or shank/thigh (ANYmal) contacts: here every colliding geom from a
        # link that is neither a foot nor a base-contact link (fused foot spheres are told apart by geom name).
        own = set(spec.foot_links) | set(spec.base_contact_links)
        penalised = [g for g in contact_adr if m.geom(g).name.rsplit("_collision_", 1)[0] not in own]
        self._feet_adr, self._base_adr, self._pen_adr = ([contact_adr[g] for g in gs] for gs in (feet, base, penalised))

        self.num_envs = n = task.num_envs
        self.sim_dt = float(m.opt.timestep)
        self.dt = task.decimation * self.sim_dt
        self.max_episode_length = math.ceil(task.episode_length_s / self.dt)
        self._resample_steps = round(task.resampling_time_s / self.dt)
        self._push_steps = math.ceil(task.push_interval_s / self.dt)
        self.rng = np.random.default_rng(seed)
        self.batch = Batch(m, n, nthread=nthread)
        # Only the last substep's contact sensors are read: the others skip the sensor stage, 3 % of a step. A
        # sensor never feeds back into the dynamics, so the physics is the same to the bit.
        self._disableflags = self.batch.expand("opt.disableflags")
        self._sensor_flags = (int(m.opt.disableflags) | int(mujoco.mjtDisableBit.mjDSBL_SENSOR),
                              int(m.opt.disableflags))
        self._randomise_model()
        self.qpos, self.qvel, self.ctrl = (self.batch.bind(f) for f in ("qpos", "qvel", "ctrl"))
        self.xfrc, self.sensordata = self.batch.bind("xfrc_applied"), self.batch.bind("sensordata")
        self._geom_xpos, self._xipos = self.batch.bind("geom_xpos"), self.batch.bind("xipos")
        self._foot_geoms = np.array(feet)
        self._foot_bodies = m.geom_bodyid[self._foot_geoms].copy()

        t = task
        self._obs_scale = np.concatenate([[t.lin_vel_scale] * 3, [t.ang_vel_scale] * 3, [1.0] * 3, t.command_scales,
                                          [t.dof_pos_scale] * 12, [t.dof_vel_scale] * 12, [1.0] * 12])
        ns = t.noise
        self._noise = np.concatenate([[ns.lin_vel] * 3, [ns.ang_vel] * 3, [ns.gravity] * 3, [0.0] * 3,
                                      [ns.dof_pos] * 12, [ns.dof_vel] * 12, [0.0] * 12]) * self._obs_scale
        self._noise *= ns.noise_level if ns.enabled else 0.0
        self._scales = {k.name: getattr(t.rewards, k.name) * self.dt for k in fields(RewardScales)}
        self._scales = {k: v for k, v in self._scales.items() if v != 0.0}
        self.commands = np.zeros((n, 3))
        self.actions, self.last_actions = np.zeros((n, 12)), np.zeros((n, 12))
        self.last_dof_vel, self.torques = np.zeros((n, 12)), np.zeros((n, 12))
        self.feet_air_time, self.last_contacts = np.zeros((n, 4)), np.zeros((n, 4), dtype=bool)
        self.episode_length = np.zeros(n, dtype=np.int64)
        self.episode_sums = {k: np.zeros(n) for k in self._scales}
        self.step_terms: dict[str, np.ndarray] = {}  # the last step's scaled terms, (num_envs,) each
        self.common_step_counter = 0
        self._force_steps = tuple(round(d / self.dt) for d in t.push_force_duration_s)  # (min, max) policy steps
        self._force_left = np.zeros(n, dtype=np.int64)  # policy steps the current force push still lasts
        self._force_next = np.zeros(n, dtype=np.int64)  # policy steps to the next force push
        self._force = np.zeros((n, 3))
        # An attack (attacker/ spaces, bounded by whoever sets them; zero unless set), as the daemon applies it:
        # forces in the world frame on the base and at each foot's contact sphere, held until replaced; a twist
        # offset on the commands the policy observes (then clipped to the command ranges); an orientation error
        # (roll, pitch, yaw, base frame) on the orientation the observed gravity is computed from.
        self.attack_base_force = np.zeros((n, 3))
        self.attack_foot_forces = np.zeros((n, len(feet), 3))
        self.attack_command = np.zeros((n, 3))
        self.attack_orientation_error = np.zeros((n, 3))
        self.command_low = np.array([t.lin_vel_x[0], t.lin_vel_y[0], t.ang_vel_z[0]])
        self.command_high = np.array([t.lin_vel_x[1], t.lin_vel_y[1], t.ang_vel_z[1]])
        self._feet_forced = False
        self.fell = np.zeros(n, dtype=bool)   # the last step ended in a fall (base contact or, if set, tilt)
        self._fall_gz = -math.cos(math.radians(t.fall_tilt_deg)) if t.fall_tilt_deg > 0 else None

    # -- model -----------------------------------------------------------------------------
    def _randomise_model(self) -> None:
        t, n, b = self.task, self.num_envs, self.built
        if t.randomize_friction:
            friction = self.batch.expand("geom_friction")
            friction[:, b.floor_geom_id, 0] = self.rng.uniform(*t.friction_range, n)
        if t.randomize_base_mass:
            mass = self.batch.expand("body_mass")
            mass[:, b.base_body_id] += self.rng.uniform(*t.added_mass_range, n)
            self.batch.set_const()

    # -- episode ---------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Reset every environment; returns the (num_envs, 48) float32 observations."""
        self.reset_idx(np.arange(self.num_envs))
        return self.compute_observations()

    def reset_idx(self, ids: np.ndarray) -> None:
        """Reset only environments `ids`: joints default x U(reset_joint_scale) at rest, base at spawn height."""
        if len(ids) == 0:
            return
        k, t = len(ids), self.task
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        q = self.qpos[ids]
        q[:, self._qadr] = self.default_dof_pos * self.rng.uniform(*t.reset_joint_scale, (k, 12))
        self.qpos[ids] = q
        v = np.zeros((k, self.qvel.shape[1]))
        v[:, :6] = self.rng.uniform(-t.reset_base_vel, t.reset_base_vel, (k, 6))
        self.qvel[ids] = v
        self.ctrl[ids] = 0.0
        self.xfrc[ids] = 0.0
        for buf in (self.attack_base_force, self.attack_foot_forces, self.attack_command,
                    self.attack_orientation_error):
            buf[ids] = 0.0
        self.batch.forward(ids)
        self._resample_commands(ids)
        for buf in (self.actions, self.last_actions, self.last_dof_vel, self.torques, self.feet_air_time):
            buf[ids] = 0.0
        self.last_contacts[ids] = False
        self.episode_length[ids] = 0
        self._force_left[ids] = 0
        self._force_next[ids] = self._force_interval(k)
        for s in self.episode_sums.values():
            s[ids] = 0.0

    def _resample_commands(self, ids: np.ndarray) -> None:
        t, k = self.task, len(ids)
        cmd = np.stack([self.rng.uniform(*t.lin_vel_x, k), self.rng.uniform(*t.lin_vel_y, k),
                        self.rng.uniform(*t.ang_vel_z, k)], axis=1)
        cmd[:, :2] *= (np.linalg.norm(cmd[:, :2], axis=1) > t.zero_command_below)[:, None]
        self.commands[ids] = cmd

    def _force_interval(self, k: int) -> np.ndarray:
        steps = self.task.push_force_interval_s / self.dt
        return np.ceil(self.rng.uniform(0.5, 1.5, k) * steps).astype(np.int64)

    # -- stepping --------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply (num_envs, 12) actions for one policy step (decimation physics steps, PD every step).

        Returns obs (num_envs, 48) float32, rewards (num_envs,), dones (num_envs,) bool, and info with
        "time_outs" (num_envs,) bool, "terms": term -> (num_envs,) this step's scaled values, and "episode":
        term -> (n_done,) reward sums of the envs that finished.
        """
        t = self.task
        self.actions = np.clip(np.asarray(actions, dtype=np.float64), -t.clip_actions, t.clip_actions)
        self._apply_pushes()
        q_des = self.default_dof_pos + t.action_scale * self.actions
        for i in range(t.decimation):
            self.torques = pd_torque(self.qpos[:, self._qadr], self.qvel[:, self._dadr], q_des, 0.0, t.kp, t.kd, 0.0,
                                     self._effort)
            self.ctrl[:, self._act] = self.torques
            self._disableflags[:] = self._sensor_flags[i == t.decimation - 1]
            self.batch.step()
        self._raise_on_error()
        self.episode_length += 1
        self.common_step_counter += 1
        resample = np.flatnonzero(self.episode_length % self._resample_steps == 0)
        self._resample_commands(resample)

        base_contact = np.any(self._contact_force(self._base_adr) > _CONTACT_N, axis=1)
        if self._fall_gz is not None:   # tilt beyond the fall angle: gravity's base-frame z above -cos(angle)
            base_contact |= projected_gravity_batch(self.qpos[:, 3:7])[:, 2] > self._fall_gz
        self.fell = base_contact.copy()
        time_outs = self.episode_length > self.max_episode_length
        dones = base_contact | time_outs
        rewards = self._compute_rewards(base_contact)
        done_ids = np.flatnonzero(dones)
        info = {"time_outs": time_outs, "terms": self.step_terms,
                "episode": {k: s[done_ids].copy() for k, s in self.episode_sums.items()}}
        self.last_actions[:] = self.actions
        self.last_dof_vel[:] = self.qvel[:, self._dadr]
        self.reset_idx(done_ids)
        return self.compute_observations(), rewards, dones, info

    def _apply_pushes(self) -> None:
        t = self.task
        if t.push_robots and self.common_step_counter % self._push_steps == 0 and self.common_step_counter > 0:
            self.qvel[:, 0:2] = self.rng.uniform(-t.max_push_vel_xy, t.max_push_vel_xy, (self.num_envs, 2))
        if t.max_push_force_n <= 0 or self._force_steps[1] == 0:
            self._compose_forces(None)
            return
        self._force_next -= 1
        start = np.flatnonzero(self._force_next <= 0)
        if len(start):
            heading = self.rng.uniform(-math.pi, math.pi, len(start))
            magnitude = self.rng.uniform(0.0, t.max_push_force_n, len(start))
            self._force[start] = np.stack([np.cos(heading), np.sin(heading), 0 * heading], axis=1) * magnitude[:, None]
            steps = self.rng.integers(self._force_steps[0], self._force_steps[1] + 1, len(start))
            self._force_left[start] = steps
            gap = self._force_interval(len(start))
            if t.push_force_chain > 0:  # drawn only when asked for, so the other configs' random streams stay
                gap[self.rng.uniform(size=len(start)) < t.push_force_chain] = 0
            self._force_next[start] = gap + steps
        active = self._force_left > 0
        self._compose_forces(np.where(active[:, None], self._force, 0.0))
        self._force_left[active] -= 1

    def _compose_forces(self, push: np.ndarray | None) -> None:
        """The base wrench (training push + attack) and the attack's foot forces, as MujocoBridge composes them:
        xfrc_applied acts at a body's centre of mass, so a foot force there carries the torque of its lever arm."""
        base = self.built.base_body_id
        wrench = self.xfrc[:, base]
        wrench[:, :3] = self.attack_base_force if push is None else push + self.attack_base_force
        self.xfrc[:, base] = wrench
        if self._feet_forced or self.attack_foot_forces.any():   # once written, rewritten (back to zero too)
            self._feet_forced = True
            f = self.attack_foot_forces
            arm = self._geom_xpos[:, self._foot_geoms] - self._xipos[:, self._foot_bodies]
            feet = np.zeros((self.num_envs, len(self._foot_bodies), 6))
            feet[:, :, :3], feet[:, :, 3:] = f, np.cross(arm, f)
            self.xfrc[:, self._foot_bodies] = feet

    def _raise_on_error(self) -> None:
        bad = [i for i in range(self.num_envs) if self.batch.error(i)] if not np.all(np.isfinite(self.qpos)) else []
        if bad:
            raise FloatingPointError(f"batch env: simulations {bad[:8]} failed: {self.batch.error(bad[0])}")

    def _contact_force(self, adrs: list[int]) -> np.ndarray:
        """(num_envs, len(adrs)) norm of each geom's net floor contact force, N."""
        cols = np.array(adrs)[:, None] + np.arange(1, 4)
        return np.linalg.norm(self.sensordata[:, cols], axis=2)

    def base_velocities(self) -> tuple[np.ndarray, np.ndarray]:
        """Base linear velocity (R^T qvel[0:3]) and angular velocity (qvel[3:6]), both base frame, (n, 3)."""
        return quat_rotate_inverse(self.qpos[:, 3:7], self.qvel[:, 0:3]), self.qvel[:, 3:6].copy()

    def _compute_rewards(self, fell: np.ndarray) -> np.ndarray:
        lin_vel_b, ang_vel_b = self.base_velocities()
        contact = self._contact_force(self._feet_adr) > _CONTACT_N
        contact_filt = contact | self.last_contacts
        self.last_contacts = contact
        first_contact = (self.feet_air_time > 0.0) & contact_filt
        self.feet_air_time += self.dt
        cap = self.task.feet_air_time_max_s
        rewarded = np.minimum(self.feet_air_time, cap) if cap > 0 else self.feet_air_time
        air = np.sum((rewarded - 0.5) * first_contact, axis=1)
        air *= np.linalg.norm(self.commands[:, :2], axis=1) > 0.1
        self.feet_air_time *= ~contact_filt
        inputs = RewardInputs(
            commands=self.commands, lin_vel_b=lin_vel_b, ang_vel_b=ang_vel_b,
            projected_gravity=projected_gravity_batch(self.qpos[:, 3:7]), torques=self.torques.copy(),
            dof_pos=self.qpos[:, self._qadr], dof_vel=self.qvel[:, self._dadr], last_dof_vel=self.last_dof_vel,
            actions=self.actions, last_actions=self.last_actions, soft_dof_limits=self.soft_dof_limits,
            collisions=self._contact_force(self._pen_adr) > _COLLISION_N, feet_air_reward=air,
            terminated=fell, dt=self.dt, tracking_sigma=self.task.tracking_sigma)
        self.step_inputs = inputs   # the state the step ended in, before any reset (the adversary's reward reads it)
        total, after_clip = np.zeros(self.num_envs), np.zeros(self.num_envs)
        for name, scale in self._scales.items():
            term = REWARDS[name](inputs) * scale
            if name in AFTER_CLIP:
                after_clip += term
            else:
                total += term
            self.episode_sums[name] += term
            self.step_terms[name] = term
        if self.task.only_positive_rewards:
            np.maximum(total, 0.0, out=total)
        return total + after_clip

    def compute_observations(self) -> np.ndarray:
        """legged_gym's 48 terms, scaled, noised (if enabled) and clipped; float32 (num_envs, 48)."""
        lin_vel_b, ang_vel_b = self.base_velocities()
        quat, commands = self.qpos[:, 3:7], self.commands
        if self.attack_orientation_error.any():
            quat = quat_multiply(quat, rpy_quat_batch(self.attack_orientation_error))
        if self.attack_command.any():
            commands = np.clip(commands + self.attack_command, self.command_low, self.command_high)
        obs = np.concatenate([lin_vel_b, ang_vel_b, projected_gravity_batch(quat), commands,
                              self.qpos[:, self._qadr] - self.default_dof_pos, self.qvel[:, self._dadr],
                              self.actions], axis=1) * self._obs_scale
        if self.task.noise.enabled:
            obs += self.rng.uniform(-1.0, 1.0, obs.shape) * self._noise
        clip = self.task.clip_obs
        return np.clip(obs, -clip, clip).astype(np.float32)
