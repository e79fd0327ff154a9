"""Piecewise-constant-curvature kinematics, the tendon map and the motor map.

Maths per DESIGN.md section 2 (Webster & Jones 2010), not the seed paper's
Eqs. (7), (16), (17), which carry typos. Section i has the bending vector
u_i = theta_i (cos phi_i, sin phi_i); q = (u_1, ..., u_n).

    R(u) = exp([w]x), w = (-u_y, u_x, 0)
    p(u) = L (c(theta) u_x, c(theta) u_y, s(theta))
    c = (1 - cos theta) / theta^2,  s = sin theta / theta

c and s are written as functions of theta^2 with Taylor series near 0, so
values and derivatives are smooth through the straight pose. All frames are
expressed in the robot base frame (z along the backbone at the base).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from estimation.compiled import FastFunction
from hardware.description import RobotDescription

_SMALL = 1e-6  # theta^2 below which the Taylor series is used [rad^2]

Array = NDArray[np.float64]


def _c_of(t2: ca.SX) -> ca.SX:
    """(1 - cos t) / t^2 as a function of t2 = t^2."""
    t = ca.sqrt(ca.fmax(t2, _SMALL))
    series = 0.5 - t2 / 24.0 + t2**2 / 720.0
    return ca.if_else(t2 < _SMALL, series, (1.0 - ca.cos(t)) / ca.fmax(t2, _SMALL))


def _s_of(t2: ca.SX) -> ca.SX:
    """sin(t) / t as a function of t2 = t^2."""
    t = ca.sqrt(ca.fmax(t2, _SMALL))
    series = 1.0 - t2 / 6.0 + t2**2 / 120.0
    return ca.if_else(t2 < _SMALL, series, ca.sin(t) / t)


def _skew(w: ca.SX) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -w[2], w[1]),
        ca.horzcat(w[2], 0, -w[0]),
        ca.horzcat(-w[1], w[0], 0),
    )


def _vee(m: ca.SX) -> ca.SX:
    return ca.vertcat(m[2, 1], m[0, 2], m[1, 0])


def section_transform(u: ca.SX, length: float | ca.SX) -> tuple[ca.SX, ca.SX]:
    """Rotation and translation of one constant-curvature arc.

    Args:
        u: Bending vector (u_x, u_y) [rad].
        length: Arc length [m].

    Returns:
        (R, p): 3x3 rotation and 3-vector translation [m] of the arc's end in
        its start frame.
    """
    t2 = u[0] ** 2 + u[1] ** 2
    c = _c_of(t2)
    s = _s_of(t2)
    w = ca.vertcat(-u[1], u[0], 0)
    k = _skew(w)
    rot = ca.SX.eye(3) + s * k + c * (k @ k)
    p = length * ca.vertcat(c * u[0], c * u[1], s)
    return rot, p


@dataclass(frozen=True)
class DiskIndex:
    """Where a disk sits.

    Attributes:
        section: Section index, from 0 at the base [-].
        fraction: Arc-length fraction within the section (1 = end disk) [-].
        is_end: Whether this is the section's end disk (which carries the IMU).
    """

    section: int
    fraction: float
    is_end: bool


class Kinematics:
    """PCC kinematics of a robot description, built once in CasADi.

    The symbolic functions (``casadi.Function``) are public for composing into
    other CasADi graphs; the ``Fast*`` wrappers evaluate them allocation-free.

    Args:
        desc: The robot description.

    Attributes:
        desc: The description.
        n_q: Configuration size, 2 per section [-].
        disks: One entry per disk, base to tip.
        f_tip: q -> (p_tip [m], R_tip) with R as a 3x3 matrix.
        f_disks: q -> (P 3xN [m], R 3x(3N)) of every disk, base to tip.
        f_ends: q -> (P 3xn [m], R 3x(3n)) of each section's end disk.
        f_jac_tip: q -> (J_p 3x2n [m/rad], J_w 3x2n [-]) of the tip,
            with J_w the spatial angular-velocity Jacobian.
        f_jac_ends: q -> J_w of each end disk stacked (3n x 2n), spatial.
        f_rp: q -> (roll, pitch) of the tip [rad] and its 2x2n Jacobian.
        tendon_matrix: A, with Delta = A q the tendon length changes [m].
        motor_matrix: M, with alpha = M q the motor angles [rad] that hold q
            without external loads: the actuation map, which includes the
            stretch of elastic tendons (:func:`actuation_matrix`).
        geometric_motor_matrix: The purely geometric map (inextensible
            tendons, :func:`motor_matrix`) [rad/rad].
        tension_offset: T0, tendon tensions straight [N] (:func:`tension_map`).
        tension_matrix: G, with T = T0 + G q the load-free tensions [N/rad].
    """

    def __init__(self, desc: RobotDescription) -> None:
        self.desc = desc
        n = desc.n_sections
        self.n_q = 2 * n
        q = ca.SX.sym("q", self.n_q)
        rot = ca.SX.eye(3)
        pos = ca.SX.zeros(3)
        disk_p: list[ca.SX] = []
        disk_r: list[ca.SX] = []
        ends_p: list[ca.SX] = []
        ends_r: list[ca.SX] = []
        disks: list[DiskIndex] = []
        for i, sec in enumerate(desc.sections):
            u = q[2 * i : 2 * i + 2]
            for f in sec.disk_fractions:
                r_f, p_f = section_transform(f * u, f * sec.length)
                disk_p.append(pos + rot @ p_f)
                disk_r.append(rot @ r_f)
                disks.append(DiskIndex(i, f, f == 1.0))
            r_e, p_e = section_transform(u, sec.length)
            pos = pos + rot @ p_e
            rot = rot @ r_e
            ends_p.append(pos)
            ends_r.append(rot)
        tip_p = pos + rot @ ca.vertcat(0, 0, desc.tool_offset)
        tip_r = rot
        self.disks = tuple(disks)

        self.f_tip = ca.Function("tip", [q], [tip_p, tip_r], ["q"], ["p", "R"])
        self.f_disks = ca.Function(
            "disks", [q], [ca.horzcat(*disk_p), ca.horzcat(*disk_r)], ["q"], ["P", "R"]
        )
        self.f_ends = ca.Function(
            "ends", [q], [ca.horzcat(*ends_p), ca.horzcat(*ends_r)], ["q"], ["P", "R"]
        )
        self.f_jac_tip = ca.Function(
            "jac_tip",
            [q],
            [ca.jacobian(tip_p, q), self._ang_jac(tip_r, q)],
            ["q"],
            ["Jp", "Jw"],
        )
        self.f_jac_ends = ca.Function(
            "jac_ends", [q], [ca.vertcat(*[self._ang_jac(r, q) for r in ends_r])], ["q"], ["Jw"]
        )
        roll = ca.atan2(tip_r[2, 1], tip_r[2, 2])
        # atan2 form of asin(-R20): same value, but a finite derivative at
        # pitch = +-90 deg (asin's is infinite there and poisoned the IK with NaN).
        pitch = ca.atan2(-tip_r[2, 0], ca.sqrt(tip_r[2, 1] ** 2 + tip_r[2, 2] ** 2 + 1e-18))
        rp = ca.vertcat(roll, pitch)
        self.f_rp = ca.Function("rp", [q], [rp, ca.jacobian(rp, q)], ["q"], ["rp", "J"])

        self.tendon_matrix = tendon_matrix(desc)
        self.geometric_motor_matrix = motor_matrix(desc)
        self.motor_matrix = actuation_matrix(desc)
        self.tension_offset, self.tension_matrix = tension_map(desc)
        self.fast_tip = FastFunction(self.f_tip)
        self.fast_jac_tip = FastFunction(self.f_jac_tip)

    @staticmethod
    def _ang_jac(rot: ca.SX, q: ca.SX) -> ca.SX:
        # [w]x = dR/dq_k R^T per column k: spatial angular velocity per unit qdot_k.
        cols = [_vee(ca.jacobian(ca.vec(rot), q[k]).reshape((3, 3)) @ rot.T) for k in
                range(q.numel())]
        return ca.horzcat(*cols)

    # numpy conveniences (allocate; not for the 1 kHz path)
    def tip(self, q: Array) -> tuple[Array, Array]:
        """Tip position [m] and rotation of configuration ``q``."""
        p, r = self.f_tip(np.asarray(q, float))
        return np.asarray(p).ravel(), np.asarray(r)

    def disk_frames(self, q: Array) -> tuple[Array, Array]:
        """Positions (N, 3) [m] and rotations (N, 3, 3) of every disk."""
        p, r = self.f_disks(np.asarray(q, float))
        pa = np.asarray(p).T
        ra = np.asarray(r).reshape(3, -1, 3).transpose(1, 0, 2)
        return pa, np.ascontiguousarray(ra)

    def end_frames(self, q: Array) -> tuple[Array, Array]:
        """Positions (n, 3) [m] and rotations (n, 3, 3) of each section's end disk."""
        p, r = self.f_ends(np.asarray(q, float))
        pa = np.asarray(p).T
        ra = np.asarray(r).reshape(3, -1, 3).transpose(1, 0, 2)
        return pa, np.ascontiguousarray(ra)

    def jacobians(self, q: Array) -> tuple[Array, Array]:
        """Tip position Jacobian [m/rad] and spatial angular-velocity Jacobian."""
        jp, jw = self.f_jac_tip(np.asarray(q, float))
        return np.asarray(jp), np.asarray(jw)

    def backbone(self, q: Array, per_section: int = 15) -> Array:
        """Backbone points (K, 3) [m], base included, for drawing."""
        pts = [np.zeros(3)]
        rot = np.eye(3)
        pos = np.zeros(3)
        for i, sec in enumerate(self.desc.sections):
            u = np.asarray(q[2 * i : 2 * i + 2], float)
            for j in range(1, per_section + 1):
                f = j / per_section
                r_f, p_f = arc_np(f * u, f * sec.length)
                pts.append(pos + rot @ p_f)
            r_e, p_e = arc_np(u, sec.length)
            pos = pos + rot @ p_e
            rot = rot @ r_e
        return np.array(pts)


def arc_np(u: Array, length: float) -> tuple[Array, Array]:
    """Numpy twin of :func:`section_transform` (rotation, translation [m])."""
    ux, uy = float(u[0]), float(u[1])
    t2 = ux * ux + uy * uy
    if t2 < _SMALL:
        c = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        s = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
    else:
        t = math.sqrt(t2)
        c = (1.0 - math.cos(t)) / t2
        s = math.sin(t) / t
    k = np.array([[0.0, 0.0, ux], [0.0, 0.0, uy], [-ux, -uy, 0.0]])
    rot = np.eye(3) + s * k + c * (k @ k)
    return rot, length * np.array([c * ux, c * uy, s])


def tendon_matrix(desc: RobotDescription) -> Array:
    """The linear tendon map A, Delta = A q.

    Tendon k of section s at angle sigma_k and radius r_k changes length by
    Delta_k = -r_k sum_{j <= s} (u_jx cos sigma_k + u_jy sin sigma_k): it is
    shortened by bending toward it in its own section and in every proximal
    section it passes through.

    Args:
        desc: The robot description.

    Returns:
        A with one row per tendon (sections in order) and 2n columns [m/rad].
    """
    rows = []
    n = desc.n_sections
    for s, sec in enumerate(desc.sections):
        for sigma in sec.tendon_angles:
            row = np.zeros(2 * n)
            for j in range(s + 1):
                row[2 * j] = -sec.tendon_radius * math.cos(sigma)
                row[2 * j + 1] = -sec.tendon_radius * math.sin(sigma)
            rows.append(row)
    return np.array(rows)


def motor_matrix(desc: RobotDescription) -> Array:
    """The motor map M, alpha = M q (block lower-triangular).

    A push-pull motor winds tendon k (shortening it by rho alpha) and releases
    tendon k + n/2 by the same amount; an independent motor winds one tendon.
    In both cases alpha = -Delta_k / rho.

    Args:
        desc: The robot description.

    Returns:
        M with one row per motor and 2n columns [rad/rad].
    """
    a = tendon_matrix(desc)
    rho = desc.motors.spool_radius
    rows = []
    base = 0
    for sec in desc.sections:
        for k in range(sec.motors):
            rows.append(-a[base + k] / rho)
        base += sec.tendons
    return np.array(rows)


def winding_matrix(desc: RobotDescription) -> Array:
    """W, the rest-length change of each tendon per motor angle [m/rad].

    A push-pull motor shortens tendon k by rho alpha and lengthens tendon
    k + n/2 by as much; an independent motor shortens one tendon.

    Args:
        desc: The robot description.

    Returns:
        (n_tendons, n_motors) matrix.
    """
    rho = desc.motors.spool_radius
    w = np.zeros((sum(s.tendons for s in desc.sections), desc.n_motors))
    for motor, (wound, released) in enumerate(motor_tendons(desc)):
        w[wound, motor] = -rho
        if released is not None:
            w[released, motor] = rho
    return w


def actuation_matrix(desc: RobotDescription) -> Array:
    """The actuation map M_e, alpha = M_e q, for elastic tendons.

    Without external loads each section is in equilibrium between its
    backbone and the tendons that cross it (its own and every distal
    section's): with tendon tensions T = T0 + K (A q - W alpha) (K = EA / l,
    l the free length from spool to anchor, A the tendon map, W the winding
    map), the moment of the tendons on section j balances its bending,
    E_j u_j = -A_j^T T. Solving for alpha gives

        M_e = M + (A^T K W)^+ E,

    with M the geometric :func:`motor_matrix` (the part that follows the path
    lengths) and ^+ the pseudo-inverse (the least-norm split over
    independent motors; an exact inverse for push-pull pairs).
    E_j = (EI - P_j g_j^2 / 12) / L_j is section j's bending stiffness,
    lowered by the compression P_j = T0 (tendons crossing j) that the tendons
    put on the chain of disks (the tendon chord across each joint spans a
    third of the gap g_j, as the plant routes it); M_e is exact for the plant
    while every tendon stays taut.

    Args:
        desc: The robot description (its ``tendons`` table).

    Returns:
        M_e with one row per motor and 2n columns [rad/rad].
    """
    tp = desc.tendons
    if tp.rigid:
        return motor_matrix(desc)
    a = tendon_matrix(desc)
    w = winding_matrix(desc)
    secs = desc.sections
    k = np.diag(tendon_stiffness(desc))
    ei = desc.backbone.bending_stiffness
    e = []
    for j, sec in enumerate(secs):
        crossing = sum(x.tendons for x in secs[j:])
        gap = sec.length / (sec.mid_disks + 1)
        e += [(ei - tp.pretension * crossing * gap**2 / 12.0) / sec.length] * 2
    return motor_matrix(desc) + np.linalg.pinv(a.T @ k @ w) @ np.diag(e)


def tendon_stiffness(desc: RobotDescription) -> Array:
    """Axial stiffness EA / l of every tendon, l its free length spool to anchor [N/m]."""
    tp = desc.tendons
    free = [sum(x.length for x in desc.sections[: s + 1]) + tp.lead_length
            for s, sec in enumerate(desc.sections) for _ in range(sec.tendons)]
    return np.asarray(tp.axial_stiffness / np.asarray(free), dtype=float)


def tension_map(desc: RobotDescription) -> tuple[Array, Array]:
    """The load-free tendon tensions T = T0 + G q while alpha = M_e q.

    T = T0 + K (A q - W alpha) with alpha from :func:`actuation_matrix`, so
    G = K (A - W M_e): the tension each bend takes to hold, used by the IK to
    keep every tendon taut and within its motor's torque. External loads
    change the real tensions; this is the model without them.

    Args:
        desc: The robot description.

    Returns:
        (T0 per tendon [N], G (n_tendons x 2n) [N/rad]); G is zero for
        inextensible tendons, whose tensions the kinematics cannot tell.
    """
    n_t = sum(s.tendons for s in desc.sections)
    t0 = np.full(n_t, desc.tendons.pretension)
    if desc.tendons.rigid:
        return t0, np.zeros((n_t, desc.n_q))
    k = np.diag(tendon_stiffness(desc))
    g = k @ (tendon_matrix(desc) - winding_matrix(desc) @ actuation_matrix(desc))
    return t0, np.asarray(g)


def friction_winding(desc: RobotDescription) -> Array:
    """Extra winding per motor that cancels sliding friction [rad].

    While a section bends, friction in the disk holes takes up to f from the
    tension of the tendon whose path shortens and adds f to its antagonist's,
    so the bend lags by their stretch. Winding each motor a further
    f / (k rho) in its direction of motion (k = EA / l of its wound tendon)
    restores the tension difference. Zero for inextensible tendons or f = 0.

    Args:
        desc: The robot description (``tendons.friction``).

    Returns:
        Amplitude per motor (n_motors,) [rad].
    """
    tp = desc.tendons
    n_m = desc.n_motors
    if tp.rigid or tp.friction <= 0.0:
        return np.zeros(n_m)
    k = tendon_stiffness(desc)
    wound = [w for w, _ in motor_tendons(desc)]
    return np.asarray(tp.friction / (k[wound] * desc.motors.spool_radius), dtype=float)


def motor_tendons(desc: RobotDescription) -> list[tuple[int, int | None]]:
    """For each motor, the tendon it winds and the one it releases (or None)."""
    out: list[tuple[int, int | None]] = []
    base = 0
    for sec in desc.sections:
        for k in range(sec.motors):
            out.append((base + k, base + k + sec.tendons // 2 if sec.actuation == "push_pull"
                        else None))
        base += sec.tendons
    return out


def to_theta_phi(q: Array) -> tuple[Array, Array]:
    """Bending angles theta [rad] and directions phi [rad] from q (display only)."""
    u = np.asarray(q, float).reshape(-1, 2)
    return np.hypot(u[:, 0], u[:, 1]), np.arctan2(u[:, 1], u[:, 0])


def from_theta_phi(theta: Array, phi: Array) -> Array:
    """q from bending angles [rad] and directions [rad]."""
    th = np.asarray(theta, float)
    ph = np.asarray(phi, float)
    return np.stack([th * np.cos(ph), th * np.sin(ph)], axis=-1).reshape(*th.shape[:-1], -1)
