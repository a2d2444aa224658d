"""Building the A1 and ANYmal C from example-robot-data's URDFs: structure, contacts, a PD stand, the IMU."""

import dataclasses
import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from bus.errors import ConfigError
from sim_bridge.model import BuiltModel, ModelBuildError, ModelSpec, build_model, urdf_path

A1 = ModelSpec(
    urdf_package="a1_description",
    urdf_file="urdf/a1.urdf",
    base_link="trunk",
    foot_links=("FL_foot", "FR_foot", "RL_foot", "RR_foot"),
    collision_links=("trunk", "thigh", "calf", "foot"),
    base_contact_links=("trunk",),
    spawn_height_m=0.42,
    imu_link="imu_link",
)
ANYMAL_C = ModelSpec(
    urdf_package="anymal_c_simple_description",
    urdf_file="urdf/anymal.urdf",
    base_link="base",
    foot_links=("LF_FOOT", "RF_FOOT", "LH_FOOT", "RH_FOOT"),
    collision_links=("base", "SHANK", "FOOT"),
    base_contact_links=("base",),
    spawn_height_m=0.6,
)
A1_DEFAULT_POSE = {
    **{f"{leg}_hip_joint": 0.1 for leg in ("FL", "RL")},
    **{f"{leg}_hip_joint": -0.1 for leg in ("FR", "RR")},
    **{f"{leg}_thigh_joint": 0.8 for leg in ("FL", "FR")},
    **{f"{leg}_thigh_joint": 1.0 for leg in ("RL", "RR")},
    **{f"{leg}_calf_joint": -1.5 for leg in ("FL", "FR", "RL", "RR")},
}
ANYMAL_C_DEFAULT_POSE = {
    **{f"{leg}_HAA": 0.0 for leg in ("LF", "RF", "LH", "RH")},
    **{f"{leg}_HFE": 0.4 for leg in ("LF", "RF")},
    **{f"{leg}_HFE": -0.4 for leg in ("LH", "RH")},
    **{f"{leg}_KFE": -0.8 for leg in ("LF", "RF")},
    **{f"{leg}_KFE": 0.8 for leg in ("LH", "RH")},
}
G = 9.81


@pytest.fixture(scope="module")
def a1() -> BuiltModel:
    return build_model(A1)


@pytest.fixture(scope="module")
def anymal_c() -> BuiltModel:
    return build_model(ANYMAL_C)


def _urdf(spec: ModelSpec) -> ET.Element:
    return ET.parse(urdf_path(spec.urdf_package, spec.urdf_file)).getroot()


def _stand(built: BuiltModel, pose: dict[str, float], kp: float, kd: float, duration_s: float):
    """Joint PD to the default pose from the spawn height: tau = kp (q_def - q) - kd qdot, clipped.

    Returns the data at the end, base z per step, and the foot positions (world, m) at 2 s and at the end.
    """
    m = built.model
    d = mujoco.MjData(m)
    q_def = np.array([pose[j] for j in built.joint_names])
    d.qpos[built.qpos_adr] = q_def
    mujoco.mj_forward(m, d)
    steps = round(duration_s / m.opt.timestep)
    z = np.empty(steps)
    feet_at_2s = None
    for k in range(steps):
        tau = kp * (q_def - d.qpos[built.qpos_adr]) - kd * d.qvel[built.dof_adr]
        d.ctrl[built.actuator_ids] = np.clip(tau, -built.effort_limit_nm, built.effort_limit_nm)
        mujoco.mj_step(m, d)
        z[k] = d.qpos[2]
        if k == round(2.0 / m.opt.timestep):
            feet_at_2s = d.geom_xpos[built.foot_geom_ids].copy()
    mujoco.mj_forward(m, d)  # sensors and contacts of the final state
    return d, z, feet_at_2s, d.geom_xpos[built.foot_geom_ids].copy()


def _sensor(built: BuiltModel, d: mujoco.MjData, name: str) -> np.ndarray:
    adr, dim = built.sensor_adr[name]
    return d.sensordata[adr : adr + dim].copy()


def _floor_contacts(built: BuiltModel, d: mujoco.MjData) -> set[int]:
    """Robot geoms touching the floor."""
    touching = set()
    for c in d.contact[: d.ncon]:
        pair = {int(c.geom1), int(c.geom2)}
        if built.floor_geom_id in pair:
            touching |= pair - {built.floor_geom_id}
    return touching


@pytest.mark.parametrize(
    ("spec", "mass_kg", "joints"),
    [
        (A1, 13.74, [f"{leg}_{part}_joint" for leg in ("FR", "FL", "RR", "RL") for part in ("hip", "thigh", "calf")]),
        (ANYMAL_C, 52.13, [f"{leg}_{j}" for leg in ("LF", "RF", "LH", "RH") for j in ("HAA", "HFE", "KFE")]),
    ],
)
def test_robot_builds_floating_with_one_torque_motor_per_urdf_joint(spec, mass_kg, joints):
    built = build_model(spec)
    m = built.model
    assert (m.nq, m.nv, m.nu) == (19, 18, 12)
    # Model order is URDF file order: the A1 file lists FR before FL and RR before RL.
    assert list(built.joint_names) == joints
    urdf = _urdf(spec)
    assert list(built.joint_names) == [j.get("name") for j in urdf.iter("joint") if j.get("type") == "revolute"]
    assert built.mass_kg == pytest.approx(mass_kg, abs=0.05)
    # The inertial repair neither invents nor drops mass: the total is the URDF's sum.
    urdf_mass = sum(float(e.get("value")) for e in urdf.iter("mass"))
    assert built.mass_kg == pytest.approx(urdf_mass, abs=1e-6)
    assert m.jnt_type[m.body_jntadr[built.base_body_id]] == mujoco.mjtJoint.mjJNT_FREE
    assert m.body(built.base_body_id).name == spec.base_link
    assert m.qpos0[2] == pytest.approx(spec.spawn_height_m)
    assert m.opt.timestep == spec.physics_dt_s
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert (m.opt.solver, m.opt.iterations) == (mujoco.mjtSolver.mjSOL_PGS, 10)


@pytest.mark.parametrize(("spec", "effort_nm"), [(A1, 33.5), (ANYMAL_C, 80.0)])
def test_per_joint_arrays_address_the_named_joint(spec, effort_nm):
    built = build_model(spec)
    m = built.model
    limits = {j.get("name"): j.find("limit") for j in _urdf(spec).iter("joint") if j.get("type") == "revolute"}
    for i, name in enumerate(built.joint_names):
        jid = m.joint(name).id
        assert built.qpos_adr[i] == m.jnt_qposadr[jid]
        assert built.dof_adr[i] == m.jnt_dofadr[jid]
        act = built.actuator_ids[i]
        assert m.actuator_trnid[act, 0] == jid
        assert m.actuator_gear[act, 0] == 1.0
        assert m.actuator_ctrllimited[act]
        np.testing.assert_allclose(m.actuator_ctrlrange[act], [-effort_nm, effort_nm])
        assert built.effort_limit_nm[i] == effort_nm
        lim = limits[name]
        np.testing.assert_allclose(built.joint_range_rad[i], [float(lim.get("lower")), float(lim.get("upper"))])
    assert not built.qpos_adr.flags.writeable


def test_positive_motor_torque_accelerates_its_joint_positively(a1):
    m = a1.model
    d = mujoco.MjData(m)
    d.qpos[2] = 5.0  # in the air: nothing touches
    i = a1.joint_names.index("FR_calf_joint")
    d.qpos[a1.qpos_adr[i]] = -1.5  # inside the calf's range
    d.ctrl[a1.actuator_ids[i]] = 5.0
    mujoco.mj_forward(m, d)
    assert d.qfrc_actuator[a1.dof_adr[i]] == pytest.approx(5.0)
    assert d.qacc[a1.dof_adr[i]] > 0


@pytest.mark.parametrize(
    ("spec", "colliding"),
    [
        (A1, {"trunk_collision_0"} | {f"{leg}_{link}_collision_0" for leg in ("FL", "FR", "RL", "RR")
                                      for link in ("thigh_shoulder", "thigh", "calf", "foot")}),
        # "SHANK" matches only the massless, geometry-free LF_SHANK... links; the shank shapes are on
        # the lower-case *_shank_fixed links and stay out of contact.
        (ANYMAL_C, {f"base_collision_{k}" for k in range(5)} | {f"{leg}_FOOT_collision_{k}" for leg in
                                                                  ("LF", "RF", "LH", "RH") for k in (0, 1)}),
    ],
)
def test_only_collision_link_geoms_can_touch_the_floor(spec, colliding):
    built = build_model(spec)
    m = built.model
    floor = built.floor_geom_id
    robot = [g for g in range(m.ngeom) if g != floor]
    touches_floor = {m.geom(g).name for g in robot if m.geom_contype[g] & m.geom_conaffinity[floor]}
    assert touches_floor == colliding
    silent = [g for g in robot if m.geom(g).name not in colliding]
    assert all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in silent)
    assert set(built.foot_geom_ids) <= {m.geom(n).id for n in colliding}
    assert {m.geom(g).name for g in built.base_geom_ids} <= colliding


@pytest.mark.parametrize("spec", [A1, ANYMAL_C])
def test_robot_geoms_never_collide_with_each_other(spec):
    m = build_model(spec).model
    ct, ca = m.geom_contype, m.geom_conaffinity
    robot = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
    assert all((ct[a] & ca[b]) == 0 and (ct[b] & ca[a]) == 0 for a in robot for b in robot)
    assert m.npair == 0
    d = mujoco.MjData(m)
    d.qpos[2] = 3.0  # clear of the floor, legs straight and overlapping at every joint
    mujoco.mj_forward(m, d)
    assert d.ncon == 0


def test_foot_geoms_are_the_spheres_of_the_foot_links(a1, anymal_c):
    for built, radius_m in [(a1, 0.02), (anymal_c, 0.03)]:
        m = built.model
        assert built.foot_names == tuple(m.geom(g).name.removesuffix("_collision_0").removesuffix("_collision_1")
                                         for g in built.foot_geom_ids)
        assert all(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE for g in built.foot_geom_ids)
        np.testing.assert_allclose(m.geom_size[built.foot_geom_ids, 0], radius_m)


def test_floor_friction_governs_the_contact_friction():
    built = build_model(dataclasses.replace(A1, floor_friction=0.4))
    d, *_ = _stand(built, A1_DEFAULT_POSE, kp=60.0, kd=1.0, duration_s=1.0)
    assert d.ncon > 0
    assert all(c.friction[0] == pytest.approx(0.4) for c in d.contact[: d.ncon])


@dataclasses.dataclass(frozen=True)
class Standing:
    built: BuiltModel
    height_m: float  # where this stand settles, measured (20 s runs: A1 kp 20 0.248, kp 60 0.288)
    data: mujoco.MjData
    z_m: np.ndarray
    feet_at_2s: np.ndarray
    feet_at_end: np.ndarray


@pytest.fixture(
    scope="module",
    params=[(A1, A1_DEFAULT_POSE, 20.0, 0.5, 0.251), (A1, A1_DEFAULT_POSE, 60.0, 2.0, 0.288),
            (ANYMAL_C, ANYMAL_C_DEFAULT_POSE, 80.0, 2.0, 0.513)],
    ids=["a1-kp20-kd0.5", "a1-kp60-kd2", "anymal_c-kp80-kd2"],
)
def standing(request) -> Standing:
    """5 s of the joint PD stand at the default pose, from the spawn height."""
    spec, pose, kp, kd, height_m = request.param
    built = build_model(spec)
    return Standing(built, height_m, *_stand(built, pose, kp, kd, duration_s=5.0))


def test_pd_stand_settles_and_stays_up(standing):
    dt = standing.built.model.opt.timestep
    last_s = standing.z_m[-round(1.0 / dt) :]
    assert last_s.mean() == pytest.approx(standing.height_m, abs=0.01)
    assert np.ptp(last_s) < 0.006  # the soft kp 20 stand is still settling by a few mm in its fifth second
    assert standing.z_m[round(2.0 / dt) :].min() > standing.height_m - 0.03
    assert standing.data.xmat[standing.built.base_body_id][8] > 0.99  # base z axis still up
    # The feet hold their ground: no creep of the soft friction.
    assert np.abs(standing.feet_at_end[:, :2] - standing.feet_at_2s[:, :2]).max() < 0.005


def test_standing_robot_touches_the_floor_with_all_four_feet_and_not_the_base(standing):
    touching = _floor_contacts(standing.built, standing.data)
    assert set(standing.built.foot_geom_ids.tolist()) <= touching
    assert not touching & set(standing.built.base_geom_ids.tolist())


def test_imu_reads_gravity_up_and_the_base_orientation_when_standing(standing):
    built, d = standing.built, standing.data
    base = built.base_body_id
    quat = _sensor(built, d, "imu_quat")
    np.testing.assert_allclose(quat * np.sign(quat[0]), d.xquat[base] * np.sign(d.xquat[base][0]), atol=1e-9)
    accel_b = _sensor(built, d, "imu_accel")
    # Specific force: the support pushes up, so at rest it is +g along world z, seen in the body frame.
    np.testing.assert_allclose(accel_b, d.xmat[base].reshape(3, 3).T @ [0.0, 0.0, G], atol=0.02)
    # ≈ (0, 0, +g) itself: the soft kp 20 A1 stand pitches about 6 deg, the others less than 1.
    assert np.linalg.norm(accel_b) == pytest.approx(G, abs=0.02)
    assert accel_b[2] > 0.99 * G
    gyro_b = _sensor(built, d, "imu_gyro")
    np.testing.assert_allclose(gyro_b, d.qvel[3:6], atol=1e-9)  # the site is aligned with the base
    np.testing.assert_allclose(gyro_b, 0.0, atol=0.05)  # kp 20 still pitches at 0.04 rad/s after 5 s


def test_imu_gyro_is_the_body_frame_rate_and_free_fall_reads_no_specific_force(a1):
    m = a1.model
    d = mujoco.MjData(m)
    d.qpos[2] = 5.0
    d.qpos[a1.qpos_adr] = [A1_DEFAULT_POSE[j] for j in a1.joint_names]  # no joint limit pushing
    half = math.radians(30.0) / 2  # base yawed 30 deg: body and world frames differ
    d.qpos[3:7] = [math.cos(half), 0.0, 0.0, math.sin(half)]
    d.qvel[3:6] = [0.1, -0.2, 0.3]  # free-joint angular velocity is in the body frame
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(_sensor(a1, d, "imu_gyro"), [0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(_sensor(a1, d, "imu_quat"), d.qpos[3:7], atol=1e-12)
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(_sensor(a1, d, "imu_accel"), 0.0, atol=1e-6)


def test_imu_site_takes_the_imu_links_frame():
    built = build_model(dataclasses.replace(ANYMAL_C, imu_link="imu_link"))
    m = built.model
    assert m.site_bodyid[built.imu_site_id] == built.base_body_id  # the link fused into the base
    np.testing.assert_allclose(m.site_pos[built.imu_site_id], [0.2488, 0.00835, 0.04628], atol=1e-9)
    # The URDF yaws ANYmal C's IMU link 90 degrees from its base.
    np.testing.assert_allclose(m.site_quat[built.imu_site_id], [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-9)


@pytest.mark.parametrize(
    ("package", "file", "named"),
    [
        ("no_such_description", "urdf/robot.urdf", ["no_such_description"]),
        ("a1_description", "urdf/a2.urdf", ["urdf/a2.urdf", "urdf/a1.urdf"]),
    ],
)
def test_missing_package_or_file_names_it_and_lists_the_robot_packages(package, file, named):
    with pytest.raises(ModelBuildError) as err:
        build_model(dataclasses.replace(A1, urdf_package=package, urdf_file=file))
    message = str(err.value)
    for expected in [*named, "a1_description", "anymal_c_simple_description", "go1_description"]:
        assert expected in message
    assert isinstance(err.value, ValueError) and isinstance(err.value, ConfigError)  # the CLI prints ConfigErrors


@pytest.mark.parametrize(
    ("change", "in_message"),
    [
        ({"base_link": "torso"}, ["base_link", "torso", "trunk"]),
        ({"foot_links": ("FL_calf", "FR_foot", "RL_foot", "RR_foot")}, ["FL_calf", "one collision sphere"]),
        ({"collision_links": ("trunk", "thigh", "calf")}, ["FL_foot", "collision_links"]),
        ({"base_contact_links": ("FL_hip",)}, ["FL_hip", "base_contact_links"]),
        ({"imu_link": "gps_link"}, ["imu_link", "gps_link"]),
    ],
)
def test_links_that_cannot_play_their_part_are_rejected_by_name(change, in_message):
    with pytest.raises(ModelBuildError) as err:
        build_model(dataclasses.replace(A1, **change))
    assert all(s in str(err.value) for s in in_message)


@pytest.mark.parametrize(
    "change",
    [{"spawn_height_m": 0.0}, {"physics_dt_s": -0.001}, {"solver_iterations": 0}, {"floor_friction": 0.0},
     {"foot_links": ("FL_foot",)}, {"friction_cone": "round"}, {"impratio": 0.0},
     # a spawn of 1e308 m was taken and made a simulation that MuJoCo reset at every step, until 2026-12-25
     {"spawn_height_m": 1e308}, {"spawn_height_m": 10.5}, {"physics_dt_s": math.inf}, {"floor_friction": math.inf},
     {"impratio": math.inf}, {"armature_kgm2": math.inf}],
)
def test_spec_rejects_out_of_range_values_naming_the_field(change):
    (field,) = change
    with pytest.raises(ValueError, match=f"^{field}: expected"):
        dataclasses.replace(A1, **change)

