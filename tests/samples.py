"""A valid instance of every message type, for tests (hand-made values)."""

from __future__ import annotations

import numpy as np

from bus import messages as m

A1_JOINTS = tuple(f"{leg}_{part}_joint" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf"))
FEET = ("FL_foot", "FR_foot", "RL_foot", "RR_foot")
# legged_gym's A1 default pose, rad
A1_DEFAULTS = {
    f"{leg}_{part}_joint": value
    for leg in ("FL", "FR", "RL", "RR")
    for part, value in (
        ("hip", 0.1 if leg in ("FL", "RL") else -0.1),
        ("thigh", 0.8 if leg[0] == "F" else 1.0),
        ("calf", -1.5),
    )
}


def sample_message(msg_type: type):
    n = len(A1_JOINTS)
    ramp = np.linspace(-1.0, 1.0, n)
    base = {"t": 1.25, "tick": 62}
    v3 = np.array([0.1, -0.2, 0.3])
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    state = dict(base_pos=v3, base_quat=quat, base_lin_vel_world=v3, base_lin_vel_body=v3, base_ang_vel_body=v3,
                 foot_names=FEET, foot_contact=np.array([True, False, True, True]))
    fields = {
        m.SensorFrame: dict(imu_quat=quat, gyro=v3, accel=np.array([0, 0, 9.81]), joint_names=A1_JOINTS,
                            q=ramp.copy(), dq=ramp * 2, tau=ramp * 3, command_tick=41,
                                bridge_fault=""),
        m.ImuSample: dict(quat=np.array([0.9998, 0.0, 0.02, 0.0]), gyro=v3, accel=np.array([0.1, 0.0, 9.8]),
                          source="mip:/dev/ttyACM0", seq=1234),
        m.JointCommand: dict(joint_names=A1_JOINTS, q_des=ramp, dq_des=ramp * 0, kp=np.full(n, 20.0),
                             kd=np.full(n, 0.5), tau_ff=ramp * 0),
        m.GroundTruth: dict(state, base_contact=False),
        m.StateEstimate: dict(state, estimator="ekf", healthy=True, nis=0.5, nis_mean=1.1, gated=1, rejected=0,
                              foot_force=np.array([40.0, 0.0, 41.0, 38.5]), velocity_std=v3 * 0.1,
                              gyro_bias=v3 * 0.01, accel_bias=v3 * 0.1),
        m.TwistCommand: dict(vx=0.4, vy=0.0, wz=-0.1, source="console-1"),
        m.ModeRequest: dict(mode="stand", source="test"),
        m.Heartbeat: dict(source="console-1", seq=7),
        m.OperatorRequest: dict(action="claim", source="console-1"),
        m.TickRecord: dict(mode="walk", command=v3, observation=np.linspace(0, 1, 48), action=ramp * 0.5,
                           watchdog=True, trip_rule="", compute_ms=1.5, attack_proposed=np.zeros(21),
                           attack_clamped=2, attack_rate_limited=5),
        m.Status: dict(mode="walk", loop_rate_hz=50.0, period_error_ms=0.1, compute_ms=0.4, missed_deadlines=0,
                       tilt_rad=0.02, estimator_healthy=True, attack_armed=False, trip_rule="", operator="console-1",
                       watchdog=True, twist=np.array([0.4, 0.0, -0.1])),
        m.Event: dict(kind="trip", rule="tilt", value=1.1, threshold=1.0, detail="test"),
        m.AttackFrame: dict(armed=True, command=v3, orientation_error=v3 * 0.1, base_force=v3 * 10,
                            foot_forces=np.arange(12.0).reshape(4, 3)),
        m.Perturbation: dict(body="trunk", force=v3 * 10, torque=v3 * 0),
    }[msg_type]
    return msg_type(**base, **fields)
