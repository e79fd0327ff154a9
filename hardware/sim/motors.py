"""The tendon drive: motor servos, gear backlash, encoders, tendon friction.

Motors. Each motor is a position servo. Per step of length dt, with
e = target - x:

    v_des = clip(K e, +-min(v_max, sqrt(2 a_max |e|)))    (can still stop in time)
    v    += clip(v_des - v, +-a_max dt)
    x    += v dt

so the shaft x never exceeds the velocity and acceleration limits. The spool
(output) angle follows the shaft through a gear backlash of width b (a play
element): ``spool = clip(spool, x - b/2, x + b/2)``. The encoder sits on the
shaft, before the backlash, and reads whole counts (``round(x / lsb) lsb``,
lsb = 2 pi / counts), as on a hobby servo, so the spool's lag in the play is
invisible to it.

Tendons. Each tendon is an elastic cable of stiffness k with rest length
``c = rest + W spool`` (W the winding matrix), plus friction in the disk
holes: an elasto-plastic (Dahl-type) element, a stick spring of stiffness
sigma (= k) anchored at length A, whose anchor is dragged along once its
force would exceed f:

    tension = k (L - c) + sigma (L - A),   A <- clip(A, L - f/sigma, L + f/sigma)

So friction adds up to f to the tension while the path length L grows and
takes up to f from it while it shrinks, and a sticking tendon holds its
length against changes of up to 2 f. Both springs act through one MuJoCo
tension-only position actuator of gain ``k + sigma`` (see
:mod:`hardware.sim.model`), with ``ctrl = (k c + sigma A) / (k + sigma)``:
MuJoCo evaluates the stick spring at the current length (a spring computed
here from the previous step's length would lag by one step, act as negative
damping and make the tendons chatter). The anchor moves after each step.
With f = 0 (or MuJoCo's own tendon frictionloss, see
:mod:`hardware.sim.config`) sigma is 0 and ``ctrl = c``.

One step of all of it is a single compiled CasADi function evaluated through
``Function.buffer()`` on preallocated arrays (the MuJoCo tendon lengths and
actuator controls are bound directly), about 1 us, where the same maths as
numpy calls on tiny arrays costs some 20 us per physics step.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from hardware.description import Motors
from hardware.native import compile_native

Array = NDArray[np.float64]


def _drive_function(n_m: int, n_t: int, n_v: int, limits: Motors, bandwidth: float,
                    dt: float, half_play: float, lsb: float, winding: Array, rest: Array,
                    stiffness: Array, stick: Array, friction: float) -> ca.Function:
    """The one-step map (target, state, L, qvel) -> (new state, ctrl, encoder, |qvel|^2)."""
    tgt = ca.SX.sym("target", n_m)
    s = ca.SX.sym("state", 3 * n_m + n_t)
    length = ca.SX.sym("length", n_t)
    qvel = ca.SX.sym("qvel", n_v)
    x, v, sp = s[:n_m], s[n_m : 2 * n_m], s[2 * n_m : 3 * n_m]
    anchor = s[3 * n_m :]
    e = tgt - x
    lim = ca.fmin(limits.max_velocity, ca.sqrt(2.0 * limits.max_acceleration * ca.fabs(e)))
    vd = ca.fmin(ca.fmax(bandwidth * e, -lim), lim)
    adt = limits.max_acceleration * dt
    v1 = v + ca.fmin(ca.fmax(vd - v, -adt), adt)
    x1 = x + v1 * dt
    sp1 = ca.fmin(ca.fmax(sp, x1 - half_play), x1 + half_play)
    k = ca.DM(stiffness)
    sig = ca.DM(stick)
    slip = ca.DM(np.where(stick > 0.0, friction / np.where(stick > 0.0, stick, 1.0), 0.0))
    a1 = ca.fmin(ca.fmax(anchor, length - slip), length + slip)
    cable = ca.DM(rest) + ca.DM(winding) @ sp1
    ctrl = (k * cable + sig * a1) / (k + sig)
    enc = ca.floor(x1 / lsb + 0.5) * lsb if lsb > 0.0 else x1
    return ca.Function("tendon_drive", [tgt, s, length, qvel],
                       [ca.vertcat(x1, v1, sp1, a1), ctrl, enc, ca.sumsqr(qvel)])


class TendonDrive:
    """The motors and tendons of a robot, stepped in place.

    Args:
        limits: Velocity, acceleration, backlash and encoder figures (robot.toml).
        bandwidth: Position-loop gain K [1/s].
        dt: Step length [s].
        winding: W (n_tendons x n_motors) [m/rad].
        rest: Cable rest lengths with the motors at zero [m].
        stiffness: Cable stiffness k of each tendon [N/m].
        stick: Stick stiffness sigma of each tendon's friction [N/m] (0: none).
        friction: Friction strength f of each tendon [N].
        length: The tendon path lengths L, read at each step (bind MuJoCo's
            ``data.ten_length``) [m].
        ctrl: Where the cable rest lengths are written (bind ``data.ctrl``) [m].
        qvel: The plant's joint velocities (bind ``data.qvel``); each step
            also reports their squared norm in :attr:`qvel_sq`, a free
            divergence check [rad^2/s^2].
        backlash: Whether the gear backlash is modelled.
        quantize: Whether the encoder rounds to whole counts.
    """

    def __init__(self, limits: Motors, bandwidth: float, dt: float, winding: Array,
                 rest: Array, stiffness: Array, stick: Array, friction: float, length: Array,
                 ctrl: Array, qvel: Array, backlash: bool = True,
                 quantize: bool = True) -> None:
        n_t, n_m = winding.shape
        self.n = n_m
        self.n_tendons = n_t
        self.limits = limits
        self.dt = dt
        self.half_play = 0.5 * limits.backlash if backlash else 0.0
        self.lsb = 2.0 * math.pi / limits.encoder_counts if quantize else 0.0
        for name, a, n in (("length", length, n_t), ("ctrl", ctrl, n_t),
                           ("qvel", qvel, qvel.size)):
            if a.shape != (n,) or a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError(f"{name} must be a contiguous float64 array of shape ({n},)")
        self._k = np.asarray(stiffness, dtype=float).copy()
        self._sigma = np.asarray(stick, dtype=float).copy()
        self._fun = _drive_function(n_m, n_t, qvel.size, limits, bandwidth, dt, self.half_play,
                                    self.lsb,
                                    np.asarray(winding, float), np.asarray(rest, float),
                                    self._k, self._sigma, friction)
        self._rest = np.asarray(rest, dtype=float).copy()
        self.target = np.zeros(n_m)
        self._state = np.zeros(3 * n_m + n_t)
        self._new = np.zeros_like(self._state)
        self._enc = np.zeros(n_m)
        #: Squared norm of the plant's qvel at the last step [rad^2/s^2].
        self.qvel_sq = np.zeros(1)
        self._length = length
        self._ctrl = ctrl
        self._buf, self._eval = self._fun.buffer()
        # the stubs want (index, buffer, size); the runtime takes a memoryview
        for i, a in enumerate((self.target, self._state, length, qvel)):
            self._buf.set_arg(i, memoryview(a))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(0, memoryview(self._new))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(1, memoryview(ctrl))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(2, memoryview(self._enc))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(3, memoryview(self.qvel_sq))  # type: ignore[call-arg,arg-type]

    # state views
    @property
    def shaft(self) -> Array:
        """Shaft angles x [rad] (a view)."""
        return self._state[: self.n]

    @property
    def velocity(self) -> Array:
        """Shaft velocities [rad/s] (a view)."""
        return self._state[self.n : 2 * self.n]

    @property
    def spool(self) -> Array:
        """Spool (output) angles after the backlash [rad] (a view)."""
        return self._state[2 * self.n : 3 * self.n]

    @property
    def friction(self) -> Array:
        """Friction force of each tendon at the current lengths, added to its tension [N]."""
        return np.asarray(self._sigma * (self._length - self._state[3 * self.n :]))

    def reset(self) -> None:
        """Motors at rest at zero, spools centred, friction relaxed; writes ctrl."""
        self.target[:] = 0.0
        self._state[:] = 0.0
        self._enc[:] = 0.0
        self._state[3 * self.n :] = self._length
        self._ctrl[:] = (self._k * self._rest + self._sigma * self._length) / (
            self._k + self._sigma)

    def set_target(self, angles: Array) -> None:
        """Set the setpoint of every motor [rad]."""
        self.target[:] = angles

    def step(self) -> None:
        """One step: friction anchors from the latest tendon lengths, motors, then ctrl."""
        self._eval()
        self._state[:] = self._new

    def at_rest(self, tol: float = 1e-9) -> bool:
        """Whether every shaft is at its target and still."""
        e = float(np.max(np.abs(self.target - self.shaft)))
        return e < tol and float(np.max(np.abs(self.velocity))) < tol

    def encoder(self) -> Array:
        """Encoder angle of every shaft after the last step [rad] (a new array)."""
        return self._enc.copy()


def _tendon_function(model: Any, paths: Sequence[Sequence[int]]) -> ca.Function:
    """The map (site_xpos, xmat, xanchor, ctrl, prm) -> (qfrc, length, force) of the tendons.

    ``model`` is the compiled robot model *with* its spatial tendons and
    position actuators (one per tendon, in tendon order), or its
    :class:`_Topology`; ``paths`` the site ids along each tendon. ``prm``
    holds per tendon the actuator gain, its length bias and the force range
    (4 n_t values, see :func:`_tendon_prm`), an input so that the generated
    code depends on the routing only.
    """
    nsite, nbody, njnt, nv = model.nsite, model.nbody, model.njnt, model.nv
    xs = ca.SX.sym("site_xpos", 3 * nsite)
    xm = ca.SX.sym("xmat", 9 * nbody)
    xa = ca.SX.sym("xanchor", 3 * njnt)
    n_t = len(paths)
    ctrl = ca.SX.sym("ctrl", n_t)
    prm = ca.SX.sym("prm", 4 * n_t)
    site_body = model.site_bodyid
    parent = model.body_parentid
    qfrc: list[Any] = [ca.SX(0.0)] * nv
    lengths, forces = [], []
    for i, path in enumerate(paths):
        length = ca.SX(0.0)
        segs = []  # (direction/length pieces of the cross-joint segments)
        for s0, s1 in zip(path[:-1], path[1:], strict=True):
            p0 = xs[3 * s0 : 3 * s0 + 3]
            p1 = xs[3 * s1 : 3 * s1 + 3]
            dif = p1 - p0
            dist = ca.sqrt(ca.dot(dif, dif))
            length = length + dist
            b0, b1 = int(site_body[s0]), int(site_body[s1])
            if b0 == b1:
                continue  # a rigid piece: no moment (as mj_tendon)
            if parent[b1] == b0:
                child, p, u = b1, p1, dif / dist
            elif parent[b0] == b1:
                child, p, u = b0, p0, -dif / dist
            else:
                raise ValueError(f"tendon {i}: sites {s0}, {s1} are on bodies that are not "
                                 "parent and child")
            if model.body_jntnum[child] != 1 or model.jnt_type[model.body_jntadr[child]] != 1:
                raise ValueError(f"tendon {i}: body {child} is not joined by one ball joint")
            segs.append((child, p, u))
        # dL/dq of the ball joint's 3 dofs (rotations about the child body's
        # axes, the columns of its xmat): col_k . ((p - anchor) x u); the
        # ancestors' dofs move both ends rigidly and contribute nothing.
        moment: list[tuple[int, Any]] = []
        for child, p, u in segs:
            j = int(model.body_jntadr[child])
            c = xa[3 * j : 3 * j + 3]
            w = ca.cross(p - c, u)
            r = xm[9 * child : 9 * child + 9]
            adr = int(model.jnt_dofadr[j])
            for k in range(3):
                moment.append((adr + k, r[k] * w[0] + r[3 + k] * w[1] + r[6 + k] * w[2]))
        gain, bias, lo, hi = prm[i], prm[n_t + i], prm[2 * n_t + i], prm[3 * n_t + i]
        f = ca.fmin(ca.fmax(gain * ctrl[i] + bias * length, lo), hi)
        for adr, jac in moment:
            qfrc[adr] = qfrc[adr] + jac * f
        lengths.append(length)
        forces.append(f)
    return ca.Function("tendon_forces", [xs, xm, xa, ctrl, prm],
                       [ca.vertcat(*qfrc), ca.vertcat(*lengths), ca.vertcat(*forces)])


def _tendon_prm(model: Any) -> Array:
    """Gain, length bias, lower and upper force bound of every tendon's actuator."""
    nt = model.ntendon
    return np.concatenate([model.actuator_gainprm[:nt, 0], model.actuator_biasprm[:nt, 1],
                           model.actuator_forcerange[:nt, 0], model.actuator_forcerange[:nt, 1]])


def compile_c(fun: ca.Function) -> ca.Function | None:
    """``fun`` as compiled C (:func:`hardware.native.compile_native`, -O1), or None.

    None without a C compiler, with ``TDCR_NO_NATIVE=1`` or when the build
    fails; -O2 is as fast here and takes twice the build time.
    """
    f, backend = compile_native(fun, ("-O1",))
    return f if backend == "c" else None


class _Topology(NamedTuple):
    """What the tendon function depends on: routing and the kinematic tree."""

    paths: tuple[tuple[int, ...], ...]
    site_bodyid: tuple[int, ...]
    body_parentid: tuple[int, ...]
    body_jntnum: tuple[int, ...]
    body_jntadr: tuple[int, ...]
    jnt_type: tuple[int, ...]
    jnt_dofadr: tuple[int, ...]
    nv: int

    # the attribute names _tendon_function reads from a model
    @property
    def nsite(self) -> int:
        return len(self.site_bodyid)

    @property
    def nbody(self) -> int:
        return len(self.body_parentid)

    @property
    def njnt(self) -> int:
        return len(self.jnt_type)


@functools.lru_cache(maxsize=16)
def _tendon_functions(key: _Topology, native: bool) -> tuple[ca.Function, ca.Function | None]:
    """The tendon function and its compiled C (None if not wanted or not built), per process."""
    fun = _tendon_function(key, key.paths)
    return fun, (compile_c(fun) if native else None)


class TendonForces:
    """The spatial tendons and their tension-only actuators, outside MuJoCo.

    MuJoCo's ``mj_tendon`` computes every tendon's Jacobian over all the dofs
    of both bodies of every segment (about half of a plant step); but a
    segment between a disk and its child only changes length with the ball
    joint between them. This evaluates the same polyline lengths, the same
    tension ``clip(kp ctrl - kp L, -max_tension, 0)`` and its generalised
    force ``J^T tension`` in one compiled CasADi function (~ a few us) on a
    model stepped *without* tendons and actuators, between ``mj_step1`` and
    ``mj_step2``: the same equations, exact to rounding. Valid only while the
    actuators add nothing to the implicit step (no cable damping, kv = 0) and
    no tendon has MuJoCo frictionloss; :func:`supported` says so.

    Args:
        model: The robot model with its tendons and actuators (routing, gains).
        paths: Site ids along each tendon.
        site_xpos: ``data.site_xpos`` of the stepped model (same sites) [m].
        xmat: ``data.xmat`` of the stepped model [-].
        xanchor: ``data.xanchor`` of the stepped model [m].
        ctrl: Actuator controls, the cable rest lengths (the drive's output) [m].
        qfrc: Where the generalised tendon forces go (``data.qfrc_applied``) [N m].
        native: Whether to compile to C (about 4 us per evaluation, against
            25-40 us in CasADi's virtual machine, which is no faster than
            MuJoCo's own tendons); :attr:`compiled` says whether it was.
    """

    def __init__(self, model: Any, paths: Sequence[Sequence[int]], site_xpos: Array,
                 xmat: Array, xanchor: Array, ctrl: Array, qfrc: Array,
                 native: bool = True) -> None:
        n_t = len(paths)
        #: Path length of every tendon at the last evaluation [m].
        self.length = np.zeros(n_t)
        #: Actuator force of every tendon (<= 0, a pull) at the last evaluation [N].
        self.force = np.zeros(n_t)
        key = _Topology(
            tuple(tuple(int(x) for x in p) for p in paths),
            tuple(int(x) for x in model.site_bodyid), tuple(int(x) for x in model.body_parentid),
            tuple(int(x) for x in model.body_jntnum), tuple(int(x) for x in model.body_jntadr),
            tuple(int(x) for x in model.jnt_type), tuple(int(x) for x in model.jnt_dofadr),
            int(model.nv))
        fun, c_fun = _tendon_functions(key, native)
        #: Whether the function runs as compiled C.
        self.compiled = c_fun is not None
        self._fun = c_fun if c_fun is not None else fun
        #: Actuator parameters (gains, biases, force ranges), read at every evaluation.
        self.prm = _tendon_prm(model)
        self._keep = (site_xpos, xmat, xanchor, ctrl, qfrc)
        self._buf, self.evaluate = self._fun.buffer()
        for i, a in enumerate((site_xpos, xmat, xanchor, ctrl, self.prm)):
            self._buf.set_arg(i, memoryview(a.reshape(-1)))  # type: ignore[call-arg,arg-type]
        for i, a in enumerate((qfrc, self.length, self.force)):
            self._buf.set_res(i, memoryview(a.reshape(-1)))  # type: ignore[call-arg,arg-type]


def supported(model: Any) -> bool:
    """Whether :class:`TendonForces` reproduces ``model``'s tendons exactly.

    Needs one position actuator per tendon, in order, without velocity gain
    (kv = 0: nothing in the implicit step), force-limited, and tendons with
    no frictionloss, spring, damping, limit or armature.
    """
    nt = model.ntendon
    if nt == 0 or model.nu != nt:
        return False
    for i in range(nt):
        if model.actuator_trntype[i] != 3 or model.actuator_trnid[i, 0] != i:  # mjTRN_TENDON
            return False
        if model.actuator_dyntype[i] != 0 or model.actuator_gaintype[i] != 0:
            return False
        if model.actuator_biastype[i] != 1 or model.actuator_biasprm[i, 0] != 0.0:
            return False
        if model.actuator_biasprm[i, 2] != 0.0 or not model.actuator_forcelimited[i]:
            return False
        if model.actuator_ctrllimited[i] or np.any(model.actuator_gear[i] != [1, 0, 0, 0, 0, 0]):
            return False
    for name in ("tendon_frictionloss", "tendon_stiffness", "tendon_damping",
                 "tendon_armature"):
        if np.any(np.asarray(getattr(model, name)) != 0.0):
            return False
    return not np.any(model.tendon_limited)
