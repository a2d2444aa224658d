"""The `ekf` estimator: leg kinematics + torque-based contacts + the error-state EKF.

One `update(frame)` per control tick: propagate with the frame's IMU sample over the time since
the last frame, detect contacts, gate and fuse each standing foot's velocity and the IMU's
attitude, and report the estimate with its health. Inputs that are not finite are refused
(counted) and never reach the filter; a filter that goes non-finite anyway is rolled back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bus import quaternion
from bus.joint_order import JointOrder
from bus.messages import SensorFrame, StateEstimate
from estimator import kernels
from estimator.contact import ContactConfig, ContactDetector, foot_forces
from estimator.ekf import FilterNoise, LegOdometryEKF, all_finite, quat_to_matrix
from estimator.kinematics import LegKinematics

# Frames in a row that do not advance the filter (a time stamp that is not finite or goes back, a step rolled back)
# before the estimate is unhealthy: 0.1 s at 50 Hz. A frozen estimate must not pass for a good one.
STALL_FRAMES = 5


@dataclass(frozen=True, slots=True)
class HealthConfig:
    gate_nis: float = 16.27          # chi-square, 3 dof, 99.9 %: a foot's or the attitude's block above it is refused
    agreement_mps: float = 0.1       # with 3+ feet standing, a foot this far from their median velocity is refused
    divergence_nis: float = 8.0      # running mean NIS per dimension above this: diverged
    window_s: float = 1.0            # time constant of that running mean
    gate_timeout_s: float = 0.3      # every standing foot refused this long: diverged (and the velocity re-opened)
    max_velocity_std: float = 0.5    # m/s, velocity standard deviation above this: diverged
    max_dt_s: float = 0.1            # a gap between frames longer than this is propagated as this long

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value, most = getattr(self, name), _HEALTH_MAX[name]
            if not (math.isfinite(value) and 0 < value <= most):
                raise ValueError(f"estimator health {name}: expected a finite value > 0 and <= {most:g}, got {value}")


# Upper bounds of the health keys: past them a check no longer checks anything (a gate that passes every
# innovation, a divergence that never trips), which the estimator must not be configured into in silence.
_HEALTH_MAX = {"gate_nis": 1000.0, "agreement_mps": 5.0, "divergence_nis": 1000.0, "window_s": 10.0,
               "gate_timeout_s": 5.0, "max_velocity_std": 5.0, "max_dt_s": 1.0}


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """The robot file's [estimator] table."""

    contact: ContactConfig
    noise: FilterNoise = field(default_factory=FilterNoise)
    health: HealthConfig = field(default_factory=HealthConfig)


class LegOdometryEstimator:
    """Turns sensor frames into `StateEstimate`s (estimator = "ekf")."""

    def __init__(self, config: EstimatorConfig, kinematics: LegKinematics) -> None:
        self.config = config
        self.kin = kinematics
        self.filter = LegOdometryEKF(config.noise)
        self.contacts = ContactDetector(config.contact, len(kinematics.foot_names))
        self._order = JointOrder(kinematics.joint_names)
        # base <- IMU rotation, None when the IMU is mounted square with the base (no products to do)
        self._imu_rot = None if np.allclose(kinematics.imu_rotation, np.eye(3)) else kinematics.imu_rotation
        self._meas = self.filter.measurement_buffer(len(kinematics.foot_names))
        self._n_feet = len(kinematics.foot_names)
        self._accept = np.zeros(len(self._meas.offered), dtype=bool)   # the slots the update takes, refilled
        self.rejected = 0
        self.reset()

    def reset(self) -> None:
        """Start again from the next frame (its orientation, zero velocity)."""
        self._last_t: float | None = None
        self._gyro = np.zeros(3)
        self._accel = np.array([0.0, 0.0, 9.81])
        self._nis_mean = 1.0
        self._all_gated_s = 0.0
        self._last_nis = 0.0
        self._force = np.full(len(self.kin.foot_names), np.nan)
        self._stalled = 0   # frames in a row that did not advance the filter
        self.contacts.reset()

    # -- one tick --------------------------------------------------------------------------
    def update(self, frame: SensorFrame) -> StateEstimate:
        order = self._order.indices(frame.joint_names)
        f64 = np.float64   # asarray: a no-op on the float64 arrays frames carry, a copy of anything else
        q, dq, tau = (np.asarray(frame.q, f64)[order], np.asarray(frame.dq, f64)[order],
                      np.asarray(frame.tau, f64)[order])
        gyro, accel, quat = (np.asarray(frame.gyro, f64), np.asarray(frame.accel, f64),
                             np.asarray(frame.imu_quat, f64))
        gyro_ok = all_finite(gyro, accel)
        joints_ok = all_finite(q, dq, tau)
        w, x, y, z = quat.tolist()
        quat_ok = math.isfinite(w + x + y + z) and w * w + x * x + y * y + z * z > 0.25
        self.rejected += (not gyro_ok) + (not joints_ok) + (not quat_ok)
        r_bi = self._imu_rot
        if gyro_ok:  # the last good sample is held over a refused one
            self._gyro = gyro if r_bi is None else r_bi @ gyro
            self._accel = accel if r_bi is None else r_bi @ accel
        imu_rot = None
        if quat_ok:
            imu_rot = quat_to_matrix(quat) if r_bi is None else quat_to_matrix(quat) @ r_bi.T
        gated, stepped = 0, False
        t = float(frame.t)
        if not math.isfinite(t):
            self.rejected += 1   # no time to step by: the frame is refused whole
        elif self._last_t is None:
            self._initialise(t, imu_rot, q, dq, joints_ok)
            stepped = True
        elif t > self._last_t:
            gated, stepped = self._step(t, imu_rot, q, dq, tau, joints_ok)
        else:
            # Back in time (a bridge's clock reset, or one frame stamped far ahead): refused, and the clock taken
            # from it, so that the frames after it step again instead of waiting for a time that is not coming.
            self.rejected += 1
            self._last_t = t
        self._stalled = 0 if stepped else self._stalled + 1
        return self._estimate(frame, gated)

    def _initialise(self, t: float, imu_rot: np.ndarray | None, q, dq, joints_ok: bool) -> None:
        rot = imu_rot if imu_rot is not None else np.eye(3)
        height = 0.0
        if joints_ok:
            feet = self.kin.evaluate(q, dq).foot_pos @ rot.T
            height = float(-feet[:, 2].min())
        self.filter.reset(rot, np.array([0.0, 0.0, height]))
        self._last_t = t

    def _step(self, t: float, imu_rot, q, dq, tau, joints_ok: bool) -> tuple[int, bool]:
        """One filter step; (blocks gated, whether the step stood: a rolled-back one did not)."""
        health = self.config.health
        dt = t - self._last_t
        self._last_t = t
        dt = min(dt, health.max_dt_s)
        ekf = self.filter
        # the filter replaces these arrays rather than writing into them, so holding them is a snapshot
        saved = (ekf.rot, ekf.vel, ekf.pos, ekf.gyro_bias, ekf.accel_bias, ekf.kf.P)
        try:
            gated, stood = self._advance(dt, imu_rot, q, dq, tau, joints_ok)
        except np.linalg.LinAlgError:   # a covariance a huge input left singular
            gated, stood = 0, False
        if not stood:   # never let one bad step poison every later one
            ekf.rot, ekf.vel, ekf.pos, ekf.gyro_bias, ekf.accel_bias, ekf.kf.P = saved
            self.rejected += 1
        return gated, stood

    def _advance(self, dt: float, imu_rot, q, dq, tau, joints_ok: bool) -> tuple[int, bool]:
        """Propagate and update; False (and nothing else changed) when that leaves the filter unusable."""
        health, ekf = self.config.health, self.filter
        ekf.propagate(self._gyro, self._accel, dt)
        m = self._meas
        n_feet = self._n_feet
        if joints_ok:
            legs = self.kin.evaluate(q, dq)
            force = foot_forces(legs.jacobian, tau[self.kin.leg_joints])
            self._force = force.dot(ekf.rot[2])  # world-vertical component of base-frame forces
            stance = self.contacts.update(self._force)
            ekf.fill_legs(m, legs.foot_pos, legs.foot_vel, self._gyro, stance)
        else:
            m.offered[:n_feet] = False
        ekf.fill_attitude(m, imu_rot)
        nis = ekf.block_nis(m)
        accept = self._accept
        dims, self._last_nis, gated, n_legs, legs_used = kernels.gate(
            m.offered, nis, m.dims, m.residual, n_feet, health.gate_nis, health.agreement_mps, accept)
        if dims:
            ekf.update(m, accept)
        if not ekf.finite():
            return gated, False
        if dims:
            alpha = min(1.0, dt / health.window_s)
            self._nis_mean += alpha * (self._last_nis / dims - self._nis_mean)
        if n_legs and not legs_used:
            self._all_gated_s += dt
            if self._all_gated_s >= health.gate_timeout_s:
                # Every standing foot disagrees with the prediction for too long: trust the legs again.
                ekf.kf.P[3:6, 3:6] += np.eye(3) * ekf.noise.initial_velocity_std**2
        elif legs_used:
            self._all_gated_s = 0.0
        return gated, True

    def diagnosis(self) -> str:
        """Why the estimate is unhealthy ("" when it is healthy)."""
        ekf, health = self.filter, self.config.health
        reasons = []
        if not ekf.finite():
            reasons.append("the filter state is not finite (or its covariance not positive)")
        if self._stalled >= STALL_FRAMES:
            reasons.append(f"{self._stalled} frames in a row did not advance the filter (no usable time stamp, or "
                           "each step rolled back)")
        if self._nis_mean > health.divergence_nis:
            reasons.append(f"mean NIS per dimension {self._nis_mean:.2f} > {health.divergence_nis}")
        if self._all_gated_s >= health.gate_timeout_s:
            reasons.append(f"every standing foot refused by the gate for {self._all_gated_s:.2f} s "
                           f">= {health.gate_timeout_s} s")
        std = float(ekf.velocity_std.max())
        if std > health.max_velocity_std:
            reasons.append(f"velocity std {std:.3f} m/s > {health.max_velocity_std} m/s")
        return "; ".join(reasons)

    def _estimate(self, frame: SensorFrame, gated: int) -> StateEstimate:
        ekf, health = self.filter, self.config.health
        vel_std = ekf.velocity_std
        # A step that left the filter unusable was rolled back, so finite() below holds; it stays as a last
        # defence (about a microsecond) because healthy is what the watchdog trusts.
        healthy = bool(0 <= self._nis_mean <= health.divergence_nis and self._all_gated_s < health.gate_timeout_s
                       and max(vel_std.tolist()) <= health.max_velocity_std and self._stalled < STALL_FRAMES
                       and ekf.finite())
        rot = ekf.rot
        return StateEstimate(
            # the filter and the detector replace these arrays every step, so they are not copied
            t=frame.t, tick=frame.tick, base_pos=ekf.pos, base_quat=quaternion.from_matrix(rot),
            base_lin_vel_world=ekf.vel, base_lin_vel_body=ekf.vel.dot(rot),
            base_ang_vel_body=self._gyro - ekf.gyro_bias, foot_names=self.kin.foot_names,
            foot_contact=self.contacts.contact, estimator="ekf", healthy=healthy, nis=self._last_nis,
            nis_mean=self._nis_mean, gated=gated, rejected=self.rejected, foot_force=self._force,
            velocity_std=vel_std, gyro_bias=ekf.gyro_bias, accel_bias=ekf.accel_bias,
        )
