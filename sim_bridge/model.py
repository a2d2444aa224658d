"""Build the MuJoCo model of a quadruped at run time from its example-robot-data URDF.

The URDF is read from the installed ``example-robot-data`` wheel (never copied into the repository), prepared
in memory and compiled with ``mujoco.MjSpec``. Visuals are dropped (.dae meshes MuJoCo cannot read); masses come
only from the URDF's ``<inertial>`` elements, never from geometry; links on fixed joints fuse into their moving
parent, so foot spheres become geoms of the calf/shank body, and every geom is named
``<URDF link>_collision_<k>`` after the link it came from. The base link gets a free joint at
``spawn_height_m``; a floor plane, an IMU site with three sensors and a torque motor per hinge joint are added.

Joint damping and friction stay as the URDF gives them (0 in both quadrupeds); the armature, which the URDFs
lack, comes from the spec. MuJoCo copies URDF effort limits into ``jnt_actfrcrange``: torque is clamped there
and by ``ctrlrange``.
"""

import importlib.metadata
import math
import pathlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

from bus.errors import ConfigError

_ROBOTS_DIR = "cmeel.prefix/share/example-robot-data/robots"
_COMPILER = {"discardvisual": "true", "inertiafromgeom": "false", "fusestatic": "true", "balanceinertia": "true"}
_TINY_INERTIA_KGM2 = 1e-6
_FLOOR, _IMU_SITE, _FREE_JOINT = "floor", "imu", "root"
# Robot geoms carry only a contype bit and the floor only the matching conaffinity bit, so every contact
# pairs one robot geom with the floor: robot geoms never collide with each other.
_ROBOT_CONTYPE, _FLOOR_CONAFFINITY = 1, 1
_CONES = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}
_IMU_SENSORS = {"imu_quat": mujoco.mjtSensor.mjSENS_FRAMEQUAT, "imu_gyro": mujoco.mjtSensor.mjSENS_GYRO,
                "imu_accel": mujoco.mjtSensor.mjSENS_ACCELEROMETER}


class ModelBuildError(ConfigError, ValueError):
    """The robot model cannot be built: a missing URDF, a bad spec, or a URDF MuJoCo rejects."""


@dataclass(frozen=True, slots=True)
class ModelSpec:
    """Which URDF to load and how to simulate it.

    Link names are URDF link names, as before fixed-joint links fuse. ``collision_links`` are case-sensitive
    substrings of link names; ``foot_links``, ``base_contact_links`` and ``imu_link`` are exact link names.
    """

    urdf_package: str  # folder under example-robot-data's robots/, e.g. "a1_description"
    urdf_file: str  # path inside the package, e.g. "urdf/a1.urdf"
    base_link: str  # link that gets the free joint
    foot_links: tuple[str, ...]  # the 4 foot links, in the robot's foot order
    collision_links: tuple[str, ...]  # link-name substrings whose collision geoms may touch the floor
    base_contact_links: tuple[str, ...]  # links whose floor contact counts as a fall
    spawn_height_m: float  # initial height of the base link origin, world z, m
    physics_dt_s: float = 0.005
    solver_iterations: int = 10  # PGS iterations; the integrator is implicitfast
    floor_friction: float = 1.0  # sliding friction coefficient of every floor contact
    imu_link: str | None = None  # link carrying the IMU site, at its origin; None: the base link origin
    # MuJoCo's default pyramidal cone lets loaded feet creep: under a joint PD at its default pose ANYmal C
    # splays and sinks from 0.51 m to 0.20 m in 20 s. An elliptic cone with impratio 100 (as in MuJoCo
    # Menagerie's quadrupeds) holds it within 2 mm, at no extra cost per step.
    friction_cone: Literal["elliptic", "pyramidal"] = "elliptic"
    impratio: float = 100.0  # ratio of frictional to normal constraint impedance
    # Reflected rotor inertia (rotor inertia x gear ratio^2) of every hinge, kg m^2; the URDFs carry none. Without
    # it, damping above ~2 I/dt on the light calves (about 1.8 N m s/rad for the A1 at 5 ms) chatters.
    armature_kgm2: float = 0.0

    def __post_init__(self) -> None:
        checks = {
            "foot_links": (len(self.foot_links) == 4, "4 link names"),
            "collision_links": (len(self.collision_links) > 0, "at least one substring"),
            "base_contact_links": (len(self.base_contact_links) > 0, "at least one link name"),
            # a spawn far above the floor falls for minutes before its first contact; one of 1e308 m overflowed the
            # first step into a simulation that MuJoCo reset at every step
            "spawn_height_m": (0 < self.spawn_height_m <= 10, "0 < h <= 10 m"),
            "physics_dt_s": (0 < self.physics_dt_s <= 0.1, "0 < dt <= 0.1 s"),
            "solver_iterations": (self.solver_iterations >= 1, ">= 1"),
            "floor_friction": (0 < self.floor_friction < math.inf, "a finite number > 0"),
            "friction_cone": (self.friction_cone in _CONES, f"one of {sorted(_CONES)}"),
            "impratio": (0 < self.impratio < math.inf, "a finite number > 0"),
            "armature_kgm2": (0 <= self.armature_kgm2 < math.inf, "a finite number >= 0 kg m^2"),
        }
        for name, (ok, expected) in checks.items():   # a ValueError: records.build names the file and [model]
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)!r}")


@dataclass(frozen=True, slots=True)
class BuiltModel:
    """A compiled model and the ids and per-joint facts the bridge needs, resolved once; arrays are read-only.

    Per-joint arrays follow ``joint_names``: MuJoCo model order, which is URDF file order (FR, FL, RR, RL on
    the A1, not the usual FL, FR, RL, RR), so map them by name. Per-foot arrays follow ``foot_names``.
    """

    model: mujoco.MjModel
    joint_names: tuple[str, ...]  # actuated hinge joints, URDF names, model order
    qpos_adr: np.ndarray  # (12,) int: data.qpos index of each joint, rad
    dof_adr: np.ndarray  # (12,) int: data.qvel / data.qfrc_* index of each joint
    actuator_ids: np.ndarray  # (12,) int: one torque motor per joint (gear 1), data.ctrl[ids] = tau in N m
    effort_limit_nm: np.ndarray  # (12,) URDF <limit effort>, N m; each motor's ctrlrange is ± this
    joint_range_rad: np.ndarray  # (12, 2) URDF lower, upper, rad; ±inf for an unlimited joint
    base_body_id: int
    foot_names: tuple[str, ...]  # = spec.foot_links
    foot_geom_ids: np.ndarray  # (4,) int: the collision sphere that came from each foot link
    base_geom_ids: np.ndarray  # int: geoms whose floor contact is a base contact
    floor_geom_id: int
    imu_site_id: int
    # (adr, dim) in data.sensordata of "imu_quat": site orientation in the world frame, (w, x, y, z);
    # "imu_gyro": angular velocity in the site frame, rad/s; "imu_accel": specific force in the site frame,
    # m/s^2, (0, 0, +9.81) at rest when level. The site frame is imu_link's frame (ANYmal C's imu_link is
    # yawed 90 deg from its base), or the base frame when imu_link is None. Empty in a training model.
    sensor_adr: dict[str, tuple[int, int]]
    mass_kg: float  # total robot mass, kg
    # With build_model(..., training=True): geom id -> sensordata address of that colliding geom's
    # floor contact sensor (found, net force xyz). Batched simulations cannot read the contact array.
    contact_sensor_adr: dict[int, int] = field(default_factory=dict)


def urdf_path(package: str, file: str) -> pathlib.Path:
    """Path of ``robots/<package>/<file>`` in the installed example-robot-data wheel."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise ModelBuildError(f"urdf_path: looked for {package}/{file} in example-robot-data, which is not "
                              "installed (pip install example-robot-data)") from err
    robots = pathlib.Path(str(dist.locate_file(_ROBOTS_DIR)))
    path = robots / package / file
    if path.is_file():
        return path
    available = sorted(p.name for p in robots.iterdir() if p.is_dir()) if robots.is_dir() else []
    if not (robots / package).is_dir():
        raise ModelBuildError(f"[model] urdf_package: no robot package {package!r} (looked for {path}); "
                              f"available robot packages: {available}")
    urdfs = sorted(str(p.relative_to(robots / package)) for p in (robots / package).rglob("*.urdf"))
    raise ModelBuildError(f"[model] urdf_file: no file {file!r} in robot package {package!r} (looked for {path}); "
                          f"its URDFs: {urdfs}; available robot packages: {available}")


def build_model(spec: ModelSpec, *, training: bool = False) -> BuiltModel:
    """Compile the robot of ``spec`` standing over a floor plane, with IMU sensors and torque motors.

    ``training`` builds the batched training environment's model: one floor contact sensor per colliding
    geom (it reads contacts through them), and neither the IMU's sensors nor the geoms that cannot collide,
    which only the daemon and a viewer read and which cost 5-7 % of its step. None of them takes part in the
    dynamics, so both models step bit-identically (tests/sim_bridge/test_batch_env.py checks it).
    """
    path = urdf_path(spec.urdf_package, spec.urdf_file)
    xml, effort_nm = _prepare_urdf(path)
    try:
        mjspec = mujoco.MjSpec.from_string(xml)
    except ValueError as err:
        raise ModelBuildError(f"{path}: MuJoCo cannot parse the URDF: {err}") from err
    # Keep the non-colliding collision shapes through the compile: they are all a viewer can draw (0.5 us/step).
    mjspec.compiler.discardvisual = False
    link_of = _name_geoms(mjspec)
    links = sorted({b.name for b in mjspec.bodies} - {"world"})
    named = {"base_link": (spec.base_link,), "foot_links": spec.foot_links,
             "base_contact_links": spec.base_contact_links, "imu_link": (spec.imu_link,) if spec.imu_link else ()}
    for key, names in named.items():
        if unknown := [n for n in names if n not in links]:
            raise ModelBuildError(f"[model] {key}: no link {unknown} in {path}; its links: {links}")
    colliding = {g for g, link in link_of.items() if any(s in link for s in spec.collision_links)}
    for geom in mjspec.geoms:
        geom.contype = _ROBOT_CONTYPE if geom.name in colliding else 0
        geom.conaffinity = 0
    foot_geoms = [_foot_sphere(mjspec, link_of, colliding, link, path) for link in spec.foot_links]
    base_geoms = [g for g in colliding if link_of[g] in spec.base_contact_links]
    if not base_geoms:
        raise ModelBuildError(f"[model] base_contact_links {list(spec.base_contact_links)}: none of their geoms in "
                              f"{path} can touch the floor with collision_links {list(spec.collision_links)}")
    if training:
        for geom in [g for g in mjspec.geoms if not g.contype]:
            mjspec.delete(geom)
    base = mjspec.body(spec.base_link)
    base.add_freejoint(name=_FREE_JOINT)
    base.pos = [0.0, 0.0, spec.spawn_height_m]  # becomes qpos0, so mj_resetData spawns there
    _add_floor(mjspec, spec.floor_friction)
    _add_imu(mjspec, spec.imu_link or spec.base_link, sensors=not training)
    if training:
        _add_floor_contact_sensors(mjspec)
    hinges = [j.name for j in mjspec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    if missing := [j for j in hinges if effort_nm.get(j, 0.0) <= 0.0]:
        raise ModelBuildError(f"{path}: hinge joints without a positive <limit effort>: {missing}")
    for joint in hinges:
        mjspec.joint(joint).armature = spec.armature_kgm2
        mjspec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT, gear=[1, 0, 0, 0, 0, 0],
                            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
                            ctrlrange=[-effort_nm[joint], effort_nm[joint]]).set_to_motor()
    opt = mjspec.option
    opt.timestep, opt.iterations = spec.physics_dt_s, spec.solver_iterations
    opt.integrator, opt.solver = mujoco.mjtIntegrator.mjINT_IMPLICITFAST, mujoco.mjtSolver.mjSOL_PGS
    opt.cone, opt.impratio = _CONES[spec.friction_cone], spec.impratio
    try:
        model = mjspec.compile()
    except ValueError as err:
        raise ModelBuildError(f"{path}: MuJoCo rejects the prepared model: {err}") from err
    return _resolve(model, spec, hinges, effort_nm, foot_geoms, base_geoms)


def _prepare_urdf(path: pathlib.Path) -> tuple[str, dict[str, float]]:
    """The URDF text with MuJoCo's compiler settings and repaired inertials, and each joint's effort limit."""
    try:
        robot = ET.fromstring(path.read_bytes())
    except ET.ParseError as err:
        raise ModelBuildError(f"{path}: not well-formed XML: {err}") from err
    if robot.tag != "robot":
        raise ModelBuildError(f"{path}: expected a <robot> root element, got <{robot.tag}>")
    # The build settings come from this module alone, never from a MuJoCo extension inside the file.
    for old in robot.findall("mujoco"):
        robot.remove(old)
    robot.insert(0, extension := ET.Element("mujoco"))
    ET.SubElement(extension, "compiler", _COMPILER)
    for link in robot.iter("link"):
        _repair_inertial(link)
    effort_nm = {j.get("name", ""): float(limit.get("effort", "0")) for j in robot.iter("joint")
                 if (limit := j.find("limit")) is not None and "effort" in limit.attrib}
    return ET.tostring(robot, encoding="unicode"), effort_nm


def _repair_inertial(link: ET.Element) -> None:
    """Make a link's inertial one MuJoCo accepts, without inventing mass.

    A zero-mass link (frames, collision-only links) loses its ``<inertial>``: it fuses into its parent and adds
    nothing, as the URDF says. A link with mass whose inertia is not positive definite or breaks the triangle
    inequality (ANYmal C's four depth cameras and ``hatch``) keeps its mass and centre of mass and gets the
    isotropic inertia of the same trace, i.e. the same mean moment of inertia.
    """
    inertial = link.find("inertial")
    if inertial is None:
        return
    mass = inertial.find("mass")
    if mass is None or float(mass.get("value", "0")) <= 0.0:
        link.remove(inertial)
        return
    inertia = inertial.find("inertia")
    if inertia is None:
        inertia = ET.SubElement(inertial, "inertia")
    i = {k: float(inertia.get(k, "0")) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")}
    tensor = np.array([[i["ixx"], i["ixy"], i["ixz"]], [i["ixy"], i["iyy"], i["iyz"]], [i["ixz"], i["iyz"], i["izz"]]])
    eig = np.linalg.eigvalsh(tensor)
    if eig[0] > 0.0 and eig[0] + eig[1] >= eig[2]:
        return
    moment = f"{max(np.trace(tensor) / 3.0, _TINY_INERTIA_KGM2):.9g}"
    inertia.attrib.update(ixx=moment, iyy=moment, izz=moment, ixy="0", ixz="0", iyz="0")


def _name_geoms(mjspec: mujoco.MjSpec) -> dict[str, str]:
    """Name every unnamed geom ``<link>_collision_<k>``; return geom name -> the URDF link it came from.

    This has to happen before compiling: fusion moves foot geoms into the calf body, after which the model no
    longer says which link a geom came from.
    """
    link_of: dict[str, str] = {}
    for body in mjspec.bodies:
        for k, geom in enumerate(body.geoms):
            geom.name = geom.name or f"{body.name}_collision_{k}"
            link_of[geom.name] = body.name
    return link_of


def _foot_sphere(mjspec: mujoco.MjSpec, link_of: dict[str, str], colliding: set[str], link: str,
                 path: pathlib.Path) -> str:
    sphere = mujoco.mjtGeom.mjGEOM_SPHERE
    spheres = [g for g, owner in link_of.items() if owner == link and mjspec.geom(g).type == sphere]
    if len(spheres) != 1:
        raise ModelBuildError(f"[model] foot_links: {link!r} in {path}: expected one collision sphere, got "
                              f"{spheres}")
    if spheres[0] not in colliding:
        raise ModelBuildError(f"[model] collision_links: the sphere of foot link {link!r} in {path} cannot touch "
                              "the floor; add a substring of the link name to collision_links")
    return spheres[0]


def _add_floor(mjspec: mujoco.MjSpec, friction: float) -> None:
    floor = mjspec.worldbody.add_geom(name=_FLOOR, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05])
    floor.contype, floor.conaffinity = 0, _FLOOR_CONAFFINITY
    # A contact takes the larger friction of its two geoms unless their priorities differ; the floor's higher
    # priority makes floor_friction the contact's friction whatever the robot geoms say (1.0 by default).
    floor.priority = 1
    floor.friction = [friction, 0.005, 0.0001]


def _add_imu(mjspec: mujoco.MjSpec, link: str, *, sensors: bool) -> None:
    mjspec.body(link).add_site(name=_IMU_SITE)
    for name, kind in _IMU_SENSORS.items() if sensors else ():
        mjspec.add_sensor(name=name, type=kind, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=_IMU_SITE)


# Contact sensor data: whether a contact was found and its force; reduce 3 = "netforce" (one net contact).
_CONTACT_DATA = (1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND)) | (1 << int(mujoco.mjtConDataField.mjCONDATA_FORCE))
_CONTACT_NETFORCE = 3


def _add_floor_contact_sensors(mjspec: mujoco.MjSpec) -> None:
    for geom in [g for g in mjspec.geoms if g.contype and g.name != _FLOOR]:
        mjspec.add_sensor(name=f"contact_{geom.name}", type=mujoco.mjtSensor.mjSENS_CONTACT,
                          objtype=mujoco.mjtObj.mjOBJ_GEOM, objname=geom.name, reftype=mujoco.mjtObj.mjOBJ_GEOM,
                          refname=_FLOOR, intprm=[_CONTACT_DATA, _CONTACT_NETFORCE, 1])


def _resolve(model: mujoco.MjModel, spec: ModelSpec, hinges: list[str], effort_nm: dict[str, float],
             foot_geoms: list[str], base_geoms: list[str]) -> BuiltModel:
    """Read the ids and per-joint arrays off the compiled model."""
    names = tuple(sorted(hinges, key=lambda j: model.joint(j).id))
    jids = [model.joint(j).id for j in names]
    limited = model.jnt_limited[jids].astype(bool)[:, None]
    base_id = model.body(spec.base_link).id
    sensors = {model.sensor(i).name: (int(model.sensor_adr[i]), int(model.sensor_dim[i]))
               for i in range(model.nsensor) if model.sensor(i).name in _IMU_SENSORS}
    contacts = {int(model.sensor_objid[i]): int(model.sensor_adr[i]) for i in range(model.nsensor)
                if model.sensor_type[i] == mujoco.mjtSensor.mjSENS_CONTACT}
    return BuiltModel(
        model=model,
        joint_names=names,
        qpos_adr=_frozen(model.jnt_qposadr[jids]),
        dof_adr=_frozen(model.jnt_dofadr[jids]),
        actuator_ids=_frozen([model.actuator(j).id for j in names]),
        effort_limit_nm=_frozen([effort_nm[j] for j in names], float),
        joint_range_rad=_frozen(np.where(limited, model.jnt_range[jids], [-np.inf, np.inf]), float),
        base_body_id=base_id,
        foot_names=spec.foot_links,
        foot_geom_ids=_frozen([model.geom(g).id for g in foot_geoms]),
        base_geom_ids=_frozen(sorted(model.geom(g).id for g in base_geoms)),
        floor_geom_id=model.geom(_FLOOR).id,
        imu_site_id=model.site(_IMU_SITE).id,
        sensor_adr=sensors,
        # The base's subtree: mass that fused into the world body (a static root link's) is not the robot's.
        mass_kg=float(model.body_subtreemass[base_id]),
        contact_sensor_adr=contacts,
    )


def _frozen(values: object, dtype: type = np.int64) -> np.ndarray:
    out = np.array(values, dtype=dtype)
    out.flags.writeable = False
    return out
