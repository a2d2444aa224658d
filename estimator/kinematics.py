"""Leg kinematics with Pinocchio, from the same URDF the simulator loads.

The base is fixed in this model (`buildModelFromUrdf` without a free flyer), so Pinocchio's
world frame is the base frame: foot positions, velocities and Jacobians come out in the
base frame directly. Joints are mapped by name; nothing assumes an order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin


@dataclass(frozen=True, slots=True)
class LegState:
    """One evaluation of the legs, arrays per foot in the estimator's foot order."""

    foot_pos: np.ndarray       # (n_feet, 3) foot positions in the base frame, m
    foot_vel: np.ndarray       # (n_feet, 3) J q̇: foot velocity relative to the base, base frame, m/s
    jacobian: np.ndarray       # (n_feet, 3, 3) d foot_pos / d q_leg, columns in `leg_joints` order


def urdf_joint_limits(urdf: Path | str, joint_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lower, upper, effort) per joint in `joint_names` order: the URDF's <limit>, as Pinocchio reads it."""
    model = pin.buildModelFromUrdf(str(urdf))
    index = {model.names[i]: model.joints[i].idx_q for i in range(1, model.njoints)}
    missing = [j for j in joint_names if j not in index]
    if missing:
        raise ValueError(f"joints {missing} are not in {urdf}")
    iq = np.array([index[j] for j in joint_names])
    return (model.lowerPositionLimit[iq].copy(), model.upperPositionLimit[iq].copy(), model.effortLimit[iq].copy())


class LegKinematics:
    """Foot positions, velocities and leg Jacobians in the base frame."""

    def __init__(self, urdf: Path | str, joint_names: tuple[str, ...], foot_names: tuple[str, ...],
                 imu_link: str | None = None) -> None:
        self.model = pin.buildModelFromUrdf(str(urdf))
        self.data = self.model.createData()
        model = self.model
        pin_joints = {model.names[i]: i for i in range(1, model.njoints)}
        missing = [j for j in joint_names if j not in pin_joints]
        if missing:
            raise ValueError(f"joints {missing} are not in {urdf} (it has {sorted(pin_joints)})")
        if any(model.joints[pin_joints[j]].nq != 1 for j in joint_names):
            raise ValueError("leg kinematics expects one-dof joints only")
        self.joint_names = tuple(joint_names)
        # Pinocchio's q index of each robot joint, in the robot's joint order.
        self._q_index = np.array([model.joints[pin_joints[j]].idx_q for j in joint_names])
        self.foot_names = tuple(foot_names)
        self._frames = []
        robot_index = {j: i for i, j in enumerate(joint_names)}
        legs = []
        for foot in foot_names:
            if not model.existFrame(foot):
                raise ValueError(f"foot {foot!r} is not a frame of {urdf}")
            fid = model.getFrameId(foot)
            chain = [model.names[j] for j in model.supports[model.frames[fid].parentJoint] if j != 0]
            leg = [robot_index[j] for j in chain if j in robot_index]
            if len(leg) != 3:
                raise ValueError(f"foot {foot!r}: expected a 3-joint leg, its chain is {chain}")
            self._frames.append(fid)
            legs.append(leg)
        # (n_feet, 3): robot-order indices of each leg's joints, hip to knee
        self.leg_joints = np.array(legs)
        leg_v = np.array([[model.joints[pin_joints[joint_names[i]]].idx_v for i in leg] for leg in legs])
        n = len(legs)
        # flat indices that take each foot's three leg columns of its linear rows out of the stacked (n, 6, nv)
        # Jacobians (np.take on flat indices costs a quarter of the same fancy index)
        self._jac_index = np.ravel_multi_index((np.arange(n)[:, None, None], np.arange(3)[None, :, None],
                                                leg_v[:, None, :]), (n, 6, model.nv))
        self._q = pin.neutral(model)
        # Pinocchio's v index of each robot joint; joints the robot does not name keep zero velocity
        self._v_index = np.array([model.joints[pin_joints[j]].idx_v for j in joint_names])
        self._dq = np.zeros(model.nv)
        self.imu_rotation = np.eye(3)      # base <- IMU
        self.imu_position = np.zeros(3)    # IMU origin in the base frame, m
        if imu_link is not None:
            if not model.existFrame(imu_link):
                raise ValueError(f"imu_link {imu_link!r} is not a frame of {urdf}")
            pin.framesForwardKinematics(model, self.data, self._q)
            placement = self.data.oMf[model.getFrameId(imu_link)]
            self.imu_rotation = placement.rotation.copy()
            self.imu_position = placement.translation.copy()

    def evaluate(self, q: np.ndarray, dq: np.ndarray) -> LegState:
        """`q`, `dq` in the robot's joint order (the names given at construction)."""
        model, data = self.model, self.data
        self._q[self._q_index] = q
        pin.computeJointJacobians(model, data, self._q)  # also runs forward kinematics
        frame = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        pos = np.array([pin.updateFramePlacement(model, data, fid).translation for fid in self._frames])
        full = np.array([pin.getFrameJacobian(model, data, fid, frame) for fid in self._frames])  # (n, 6, nv)
        self._dq[self._v_index] = dq
        # one product over all columns: a foot's Jacobian is zero outside its own leg's (so a non-finite dq
        # spoils every foot's velocity; the estimator evaluates only finite joints)
        return LegState(foot_pos=pos, foot_vel=full[:, :3].dot(self._dq), jacobian=full.take(self._jac_index))
