"""MJCF generation: the robot (from a RobotDescription) and a bare rod.

Both are built by one chain generator, :func:`chain_bodies`:

- Nodes (disks, or rod stations) sit on the backbone at arc lengths s_j. Each
  node is a body whose frame is the backbone frame at s_j (z along the
  backbone). It is joined to the previous node by an elastic **ball joint at
  the middle of the gap** between them, with stiffness ``EI / ds`` (ds the
  gap) and damping. So node orientations are exact for a uniformly bent rod
  (each joint carries the bend of one gap), and node positions lie on chords
  shorter than the arc's by the factor ``cos(d/2) / sinc(d/2) ~ 1 - d^2/12``
  (d the bend per gap: 0.8 % at 18 deg per gap, the robot's largest). Over
  random configurations of the reference robot this alone puts the tip a
  median 1.5 mm from the PCC arc.
- Each node body carries the rod from the joint below it to the joint above
  it (a capsule with the rod's mass) and, for disks, a box of the disk's size
  and mass.

The robot adds:

- Tendons: MuJoCo spatial tendons, routed through sites on every disk they
  pass (distal sections' tendons run through all proximal disks). Each disk
  holds two sites per tendon, ``ds/3`` below and above the disk plane, joined
  rigidly by the disk body. The free chord across each joint then spans
  ``ds/3``, and the tendon's length across a gap bent by d is
  ``ds (1 - d^2/24) - 2 rho sin(d/2)`` to O(d^4), rho being the hole's offset
  toward the bend: exactly what a tendon between the holes of two disks on a
  continuously bent rod gets. (With one site in each disk plane the kinked
  chain would shorten every tendon by ``ds d^2/8``, three times too much, and
  the tendons of a push-pull pair would go slack together at large bends.)
- Actuation: one tension-only position actuator per tendon: force
  ``kp (ctrl - length) - c length_dot`` clipped to ``[-max_tension, 0]``, so
  the actuator *is* the elastic cable, of stiffness ``k = EA / l`` (l its
  free length from spool to anchor), plus the stick element of its friction
  (``kp = k + sigma``). Slack (length < ctrl) gives zero force. The drive
  (:mod:`hardware.sim.motors`) sets ``ctrl`` from the cable rest length
  ``rest_ctrl + W @ spool_angle`` (a push-pull motor at alpha > 0 shortens
  tendon k by rho alpha and releases tendon k + n/2 by as much) and the
  friction anchor.
- Friction: by default an elasto-plastic (stick-slip) element per tendon,
  whose stick spring is part of the actuator gain and whose anchor the drive
  moves (see :mod:`hardware.sim.motors`); or MuJoCo's tendon ``frictionloss``
  (a soft constraint: it creeps back at rest, and is slow).
- IMU sites (gyro and accelerometer sensors) on each end disk, rotated by the
  configured misalignment; a payload body at the tip; gravity along the
  mounting's direction. The world frame *is* the robot base frame, so every
  pose MuJoCo reports is already in base coordinates.

Joint damping is stiffness-proportional, ``c = 2 zeta k / omega_1``, so the
first bending mode of the backbone (without tendons) has the damping ratio
``backbone.damping_ratio`` of robot.toml.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.linalg import eigh

from hardware.description import RobotDescription
from hardware.errors import ConfigError
from hardware.sim.config import SimConfig

Array = NDArray[np.float64]

#: Payload mass/inertia used when the payload is zero (MuJoCo wants positive values).
_TINY_MASS = 1e-9  # [kg]
#: Base plate half thickness (visual only) [m].
_BASE_HALF = 0.002


@dataclass(frozen=True)
class ChainNode:
    """One body of a backbone chain.

    Attributes:
        name: Body name.
        gap: Arc length from the previous node (or the base) [m].
        mass: Mass of the disk at the node, rod excluded [kg] (0: rod only).
        half_size: Half sizes of the disk box (x, y, z) [m], or None.
        body_xml: Extra XML inside the body (sites), one string per element.
    """

    name: str
    gap: float
    mass: float = 0.0
    half_size: tuple[float, float, float] | None = None
    body_xml: tuple[str, ...] = ()


def _f(x: float) -> str:
    return f"{x:.10g}"


def _v(xs: Sequence[float]) -> str:
    return " ".join(_f(x) for x in xs)


def chain_bodies(nodes: Sequence[ChainNode], bending_stiffness: float, rod_radius: float,
                 rod_density: float, armature: float, frictionloss: float = 0.0,
                 child_xml: Sequence[str] = ()) -> list[str]:
    """Nested MJCF bodies of a backbone chain (see the module docstring).

    Args:
        nodes: Nodes from the base outward.
        bending_stiffness: EI of the backbone [N m^2].
        rod_radius: Radius of the rod, for its mass and inertia [m].
        rod_density: Rod density [kg/m^3].
        armature: Rotor inertia of every ball joint [kg m^2].
        frictionloss: Dry friction of every joint [N m].
        child_xml: XML placed inside the last node (e.g. a payload body).

    Returns:
        MJCF lines, to be placed inside the base body.
    """
    area = math.pi * rod_radius**2
    lines: list[str] = []
    for j, nd in enumerate(nodes):
        above = nodes[j + 1].gap / 2.0 if j + 1 < len(nodes) else 0.0
        lines.append(f'<body name="{nd.name}" pos="0 0 {_f(nd.gap)}">')
        lines.append(
            f'<joint name="j_{nd.name}" type="ball" pos="0 0 {_f(-nd.gap / 2.0)}" '
            f'stiffness="{_f(bending_stiffness / nd.gap)}" armature="{_f(armature)}" '
            f'frictionloss="{_f(frictionloss)}"/>'
        )
        rod_len = nd.gap / 2.0 + above
        lines.append(
            f'<geom name="rod_{nd.name}" type="capsule" size="{_f(rod_radius)}" '
            f'fromto="0 0 {_f(-nd.gap / 2.0)} 0 0 {_f(above)}" '
            f'mass="{_f(rod_density * area * rod_len)}"/>'
        )
        if nd.half_size is not None and nd.mass > 0.0:
            lines.append(f'<geom name="disk_{nd.name}" type="box" size="{_v(nd.half_size)}" '
                         f'mass="{_f(nd.mass)}"/>')
        lines.extend(nd.body_xml)
    lines.extend(child_xml)
    lines.extend("</body>" for _ in nodes)
    return lines


def _header(name: str, timestep: float, gravity: Sequence[float]) -> list[str]:
    return [
        f'<mujoco model="{name}">',
        '<compiler angle="radian" autolimits="true"/>',
        f'<option timestep="{_f(timestep)}" integrator="implicitfast" '
        f'gravity="{_v(gravity)}" jacobian="sparse">',
        '<flag contact="disable" autoreset="disable"/>',
        "</option>",
        '<default><geom contype="0" conaffinity="0" rgba="0.8 0.8 0.85 1"/>'
        '<site size="0.001"/></default>',
    ]


def set_backbone_damping(model: mujoco.MjModel, damping_ratio: float) -> float:
    """Set stiffness-proportional joint damping for a first-mode damping ratio.

    The first mode is that of the backbone alone (springs and inertia, no
    tendons) about the model's reference pose.

    Args:
        model: A compiled chain model (ball joints with stiffness); modified.
        damping_ratio: Wanted damping ratio of the first mode [-].

    Returns:
        The first natural frequency omega_1 [rad/s].
    """
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    stiff = np.zeros(model.nv)
    for j in range(model.njnt):
        adr = model.jnt_dofadr[j]
        n = 3 if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL else 1
        stiff[adr : adr + n] = model.jnt_stiffness[j]
    if np.any(stiff <= 0.0):
        raise ConfigError("model", "stiffness", 0.0, "positive stiffness in every joint")
    w2 = eigh(np.diag(stiff), mass, eigvals_only=True, subset_by_index=[0, 0])
    omega1 = math.sqrt(float(w2[0]))
    model.dof_damping[:] = 2.0 * damping_ratio * stiff / omega1
    return omega1


@dataclass(frozen=True, eq=False)
class PlantModel:
    """A compiled robot model and where things are in it.

    Attributes:
        model: The compiled MuJoCo model.
        xml: Its MJCF.
        disk_bodies: Body id of every disk, base to tip (the order of
            ``estimation.kinematics.Kinematics.disks``).
        end_bodies: Body id of each section's end disk.
        tool_offset: Tip point beyond the last end disk along its z [m].
        imu_sites: Site id of each IMU.
        gyro_adr: Index in ``sensordata`` of the first gyro value; gyros of
            all IMUs follow as (n, 3), then the accelerometers as (n, 3).
        acc_adr: Index in ``sensordata`` of the first accelerometer value.
        payload_body: Body id of the payload.
        tendon_stiffness: Cable stiffness k of each tendon [N/m].
        stick_stiffness: Stiffness sigma of each tendon's friction stick
            element [N/m] (0 without elasto-plastic friction); the actuator's
            gain is k + sigma (see :mod:`hardware.sim.motors`).
        rest_ctrl: Cable rest length with every motor at zero, the
            pretension applied [m].
        winding: W (n_tendons x n_motors): ctrl = rest_ctrl + W @ spool [m/rad].
        first_mode: First bending frequency of the bare backbone [rad/s].
        tendon_names: Name of every tendon, in tendon (and actuator) order.
        tendon_paths: Site ids along every tendon, base to anchor.
        bare_model: The same model without tendons and actuators (same
            bodies, joints, sites, sensors, damping), stepped with
            :class:`~hardware.sim.motors.TendonForces` in their place.
    """

    model: mujoco.MjModel
    xml: str
    disk_bodies: tuple[int, ...]
    end_bodies: tuple[int, ...]
    tool_offset: float
    imu_sites: tuple[int, ...]
    gyro_adr: int
    acc_adr: int
    payload_body: int
    tendon_stiffness: Array
    stick_stiffness: Array
    rest_ctrl: Array
    winding: Array
    first_mode: float
    tendon_names: tuple[str, ...] = field(default=())
    tendon_paths: tuple[tuple[int, ...], ...] = field(default=())
    bare_model: mujoco.MjModel | None = None


def _rotvec_quat(v: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation vector [rad]."""
    th = math.sqrt(sum(x * x for x in v))
    if th < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(th / 2.0) / th
    return (math.cos(th / 2.0), v[0] * s, v[1] * s, v[2] * s)


def winding_matrix(desc: RobotDescription) -> Array:
    """W with ctrl = rest_ctrl + W @ alpha: which tendon each motor winds [m/rad].

    A push-pull motor k of a section winds the section's tendon k (shortening
    its rest length by rho alpha) and releases tendon k + n/2; an independent
    motor winds one tendon. Same routing as ``estimation.kinematics``'s motor
    map, re-derived here because hardware must not import estimation.

    Args:
        desc: The robot description.

    Returns:
        (n_tendons, n_motors) matrix.
    """
    n_t = sum(s.tendons for s in desc.sections)
    rho = desc.motors.spool_radius
    w = np.zeros((n_t, desc.n_motors))
    base = 0
    motor = 0
    for sec in desc.sections:
        for k in range(sec.motors):
            w[base + k, motor] = -rho
            if sec.actuation == "push_pull":
                w[base + k + sec.tendons // 2, motor] = rho
            motor += 1
        base += sec.tendons
    return w


def robot_mjcf(desc: RobotDescription, cfg: SimConfig,
               tendons_on: bool = True) -> tuple[str, list[float]]:
    """MJCF of the robot (see the module docstring).

    Args:
        desc: The robot description.
        cfg: The plant configuration.
        tendons_on: False leaves out the spatial tendons and their actuators
            (every body, joint, site and sensor stays, with the same ids): the
            model :class:`~hardware.sim.motors.TendonForces` steps.

    Returns:
        (xml, free tendon length of each tendon from spool to anchor [m]).

    Raises:
        ConfigError: If the description has more sections than IMU mountings.
    """
    if desc.n_imus > len(cfg.imu_mounting.misalignment):
        raise ConfigError(cfg.source, "imu_mounting", desc.n_imus,
                          f"at most {len(cfg.imu_mounting.misalignment)} IMUs")
    g = desc.gravity_in_base if cfg.loads.gravity else (0.0, 0.0, 0.0)
    lines = _header(desc.name, cfg.integration.timestep, g)
    secs = desc.sections
    gaps = [sec.length / (sec.mid_disks + 1) for sec in secs]
    tendons = [(s, k) for s, sec in enumerate(secs) for k in range(sec.tendons)]

    def hole(s: int, k: int) -> tuple[float, float]:
        sig = secs[s].tendon_angles[k]
        r = secs[s].tendon_radius
        return r * math.cos(sig), r * math.sin(sig)

    paths: dict[tuple[int, int], list[str]] = {}
    base_xml: list[str] = []
    for s, k in tendons:
        x, y = hole(s, k)
        nm = f"t{s}_{k}_base"
        base_xml.append(f'<site name="{nm}" pos="{_f(x)} {_f(y)} {_f(gaps[0] / 3.0)}"/>')
        paths[(s, k)] = [nm]

    nodes: list[ChainNode] = []
    imu_sites: list[str] = []
    ends: list[str] = []
    disk_names: list[str] = []
    arm = 0.5 * desc.disks.width
    for si, sec in enumerate(secs):
        gap = gaps[si]
        for j, f in enumerate(sec.disk_fractions):
            end = f == 1.0
            name = f"s{si}_end" if end else f"s{si}_d{j}"
            nxt = gap if not end else (gaps[si + 1] if si + 1 < len(secs) else gap)
            xml: list[str] = []
            for s, k in tendons:
                if s < si:
                    continue
                x, y = hole(s, k)
                lo = f"t{s}_{k}_{name}_lo"
                xml.append(f'<site name="{lo}" pos="{_f(x)} {_f(y)} {_f(-gap / 3.0)}"/>')
                paths[(s, k)].append(lo)
                if s == si and end:  # the tendon's anchor, in the end disk plane
                    an = f"t{s}_{k}_anchor"
                    xml.append(f'<site name="{an}" pos="{_f(x)} {_f(y)} 0"/>')
                    paths[(s, k)].append(an)
                else:
                    hi = f"t{s}_{k}_{name}_hi"
                    xml.append(f'<site name="{hi}" pos="{_f(x)} {_f(y)} {_f(nxt / 3.0)}"/>')
                    paths[(s, k)].append(hi)
            thick = desc.disks.end_thickness if end else desc.disks.mid_thickness
            if end:
                q = _rotvec_quat(cfg.imu_mounting.misalignment[si])
                imu = f"imu{si}"
                xml.append(f'<site name="{imu}" pos="0 0 {_f(thick / 2.0)}" quat="{_v(q)}" '
                           'size="0.004" rgba="0.9 0.2 0.2 1"/>')
                imu_sites.append(imu)
                ends.append(name)
            nodes.append(ChainNode(
                name=name, gap=gap,
                mass=desc.disks.end_mass if end else desc.disks.mid_mass,
                half_size=(arm, arm, thick / 2.0), body_xml=tuple(xml)))
            disk_names.append(name)

    pl = cfg.loads
    pm = max(pl.payload, _TINY_MASS)
    pi = max(0.4 * pm * pl.payload_radius**2, _TINY_MASS)
    payload = [
        f'<body name="payload" pos="0 0 {_f(desc.tool_offset + pl.payload_offset)}">',
        f'<inertial pos="0 0 0" mass="{_f(pm)}" diaginertia="{_v((pi, pi, pi))}"/>',
        "</body>",
    ]
    bb = desc.backbone
    lines.append("<worldbody>")
    lines.append('<body name="base">')
    lines.append(f'<geom name="base_plate" type="box" size="{_v((arm, arm, _BASE_HALF))}" '
                 f'pos="0 0 {_f(-_BASE_HALF)}" mass="0.05"/>')
    lines.extend(base_xml)
    lines.extend(chain_bodies(nodes, bb.bending_stiffness, bb.rod_radius, bb.rod_density,
                              cfg.backbone.armature, cfg.backbone.joint_frictionloss, payload))
    lines.append("</body>")
    lines.append("</worldbody>")

    tc = cfg.tendons
    free = [sum(sec.length for sec in secs[: s + 1]) + tc.lead_length for s, _ in tendons]
    if not tendons_on:
        lines.extend(_sensors(imu_sites))
        return "\n".join(lines), free
    fl = tc.frictionloss if tc.friction_model == "frictionloss" else 0.0
    lines.append("<tendon>")
    for s, k in tendons:
        sites = "".join(f'<site site="{p}"/>' for p in paths[(s, k)])
        lines.append(f'<spatial name="t{s}_{k}" frictionloss="{_f(fl)}" '
                     f'width="0.0006">{sites}</spatial>')
    lines.append("</tendon>")
    stick = 1.0 if tc.friction_model == "elastoplastic" and tc.frictionloss > 0.0 else 0.0
    lines.append("<actuator>")
    for (s, k), length in zip(tendons, free, strict=True):
        kp = tc.axial_stiffness / length * (1.0 + stick)  # cable + friction stick element
        lines.append(
            f'<position name="a{s}_{k}" tendon="t{s}_{k}" kp="{_f(kp)}" '
            f'kv="{_f(tc.damping)}" forcerange="{_f(-tc.max_tension)} 0"/>'
        )
    lines.append("</actuator>")
    lines.extend(_sensors(imu_sites))
    return "\n".join(lines), free


def _sensors(imu_sites: Sequence[str]) -> list[str]:
    lines = ["<sensor>"]
    lines += [f'<gyro name="{nm}_gyro" site="{nm}"/>' for nm in imu_sites]
    lines += [f'<accelerometer name="{nm}_acc" site="{nm}"/>' for nm in imu_sites]
    lines += ["</sensor>", "</mujoco>"]
    return lines


def build_robot(desc: RobotDescription, cfg: SimConfig) -> PlantModel:
    """Generate, compile and index the robot model.

    Args:
        desc: The robot description.
        cfg: The plant configuration.

    Returns:
        The compiled model with its index.

    Raises:
        ConfigError: If MuJoCo refuses the generated model (named with the
            description's source).
    """
    xml, free = robot_mjcf(desc, cfg)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise ConfigError(desc.source, "<generated MJCF>", str(exc),
                          "a model MuJoCo compiles") from None
    omega1 = set_backbone_damping(model, desc.backbone.damping_ratio)

    def bid(name: str) -> int:
        return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name))

    disks: list[int] = []
    ends: list[int] = []
    for si, sec in enumerate(desc.sections):
        for j, f in enumerate(sec.disk_fractions):
            end = f == 1.0
            disks.append(bid(f"s{si}_end" if end else f"s{si}_d{j}"))
            if end:
                ends.append(disks[-1])
    imu_sites = tuple(int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"imu{i}"))
                      for i in range(desc.n_imus))
    gyro0 = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "imu0_gyro"))
    acc0 = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, "imu0_acc"))

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    tc = cfg.tendons
    stiffness = tc.axial_stiffness / np.array(free)
    elasto = tc.friction_model == "elastoplastic" and tc.frictionloss > 0.0
    stick = stiffness.copy() if elasto else np.zeros_like(stiffness)
    model.actuator_gainprm[:, 0] = stiffness + stick  # exact (the MJCF rounds to 10 digits)
    model.actuator_biasprm[:, 1] = -(stiffness + stick)
    rest = np.array(data.ten_length) - tc.pretension / stiffness
    names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_TENDON, i) or ""
                  for i in range(model.ntendon))
    paths = []
    for i in range(model.ntendon):
        adr, num = int(model.tendon_adr[i]), int(model.tendon_num[i])
        if np.any(model.wrap_type[adr : adr + num] != mujoco.mjtWrap.mjWRAP_SITE):
            raise ConfigError(desc.source, "<generated MJCF>", names[i],
                              "tendons routed through sites only")
        paths.append(tuple(int(x) for x in model.wrap_objid[adr : adr + num]))
    bare = mujoco.MjModel.from_xml_string(robot_mjcf(desc, cfg, tendons_on=False)[0])
    same = (bare.nbody, bare.njnt, bare.nv, bare.nsite, bare.nsensor) == (
        model.nbody, model.njnt, model.nv, model.nsite, model.nsensor)
    if not same or np.any(bare.sensor_adr != model.sensor_adr):
        raise ConfigError(desc.source, "<generated MJCF>", "tendon-free model",
                          "the same bodies, joints, sites and sensors as the full model")
    bare.dof_damping[:] = model.dof_damping
    return PlantModel(
        model=model, xml=xml, disk_bodies=tuple(disks), end_bodies=tuple(ends),
        tool_offset=desc.tool_offset, imu_sites=imu_sites,
        gyro_adr=int(model.sensor_adr[gyro0]), acc_adr=int(model.sensor_adr[acc0]),
        payload_body=bid("payload"), tendon_stiffness=stiffness, stick_stiffness=stick,
        rest_ctrl=rest,
        winding=winding_matrix(desc), first_mode=omega1, tendon_names=names,
        tendon_paths=tuple(paths), bare_model=bare,
    )


@dataclass(frozen=True)
class RodSpec:
    """A bare elastic rod, clamped at its base.

    Attributes:
        name: Model name.
        length: Rod length [m].
        radius: Rod radius [m].
        youngs_modulus: Young's modulus [Pa].
        density: Density [kg/m^3].
    """

    name: str
    length: float
    radius: float
    youngs_modulus: float
    density: float

    @property
    def bending_stiffness(self) -> float:
        """EI [N m^2]."""
        return self.youngs_modulus * math.pi * self.radius**4 / 4.0


def rod_mjcf(rod: RodSpec, segments: int, timestep: float = 1e-3,
             gravity: Sequence[float] = (0.0, 0.0, -9.81), armature: float = 0.0) -> str:
    """MJCF of a bare rod along +z from the origin, by the robot's chain generator.

    The rod has ``segments`` equal gaps; its nodes are bodies ``n1`` ..
    ``n{segments}`` (``n{segments}`` at the tip), each with a site of the
    same name at the node.

    Args:
        rod: The rod.
        segments: Number of gaps (joints) [-].
        timestep: MuJoCo step [s].
        gravity: Gravity vector [m/s^2].
        armature: Rotor inertia of every joint [kg m^2].

    Returns:
        The MJCF.
    """
    if segments < 2:
        raise ConfigError("rod_mjcf", "segments", segments, "an integer >= 2")
    gap = rod.length / segments
    nodes = [ChainNode(name=f"n{j}", gap=gap, body_xml=(f'<site name="n{j}"/>',))
             for j in range(1, segments + 1)]
    lines = _header(rod.name, timestep, gravity)
    lines.append("<worldbody>")
    lines.append('<body name="base"><site name="n0"/>')
    lines.extend(chain_bodies(nodes, rod.bending_stiffness, rod.radius, rod.density, armature))
    lines.append("</body></worldbody></mujoco>")
    return "\n".join(lines)
