"""The reachability check that runs before anything moves.

:func:`check_reachable` samples a reference over its whole duration and, at
each sample, solves a small bounded inverse kinematics problem, warm-started
along the path, then checks the motor rates the tip velocity needs:

- bend cones |u_i| <= max_bend_i (the true circle, not the QP's polygon);
- motor strokes |alpha_m| <= stroke with alpha = M q;
- motor rates |alpha_dot_m| <= max_velocity. The needed rate is the lower of
  two witnesses: the instantaneous q_dot of least motor-space norm with
  J q_dot = v (refined, when it breaks the limit, to the exact
  min max |M q_dot| by a linear program), and the rate along the IK path,
  M (q_k - q_{k-1}) / dt, which stays finite where the first overstates the
  need near a singularity (the straight pose).

The IK is a projected Levenberg-Marquardt on q: the task error (over its
tolerance) is minimised while iterates stay inside the limits (bend cones by
radial projection, a limit the step presses on held as an equality, strokes
by step truncation). The task error and Jacobian are compiled once in CasADi
and called allocation-free through :class:`~estimation.compiled.FastFunction`;
each sample starts from the previous solution plus q_dot dt, and when that
fails, from the nearest configurations of a sampled workspace cloud. A sample
is reachable when the tip is within ``position_tol`` (default 1 mm) and the
tip roll/pitch within ``attitude_tol`` (default 0.5 deg), every limit held.
"Closest point found" in a refusal is what the search found, an upper bound
on the true distance.

An unreachable reference raises :class:`UnreachableReference`, whose message
names the time [s], the point (in mm, or deg for roll/pitch) and the limit it
breaks: a section's bend cone, a motor's stroke, a motor's rate, or "outside
the workspace" (too far from the base, or unreachable even ignoring limits).
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog
from scipy.spatial import cKDTree

from estimation.compiled import FastFunction
from estimation.kinematics import Kinematics
from hardware.description import RobotDescription
from hardware.errors import TdcrError
from trajectories.base import Reference, ReferenceSample

Array = NDArray[np.float64]

_LIMIT_TOL = 1e-6  # [rad] excess over a bend cone or stroke still counted as held
_MAX_STEP = 0.5  # [rad] largest step per iteration (inf norm)
_MAX_PREDICT = 0.05  # [rad] largest warm-start prediction q_dot dt used
_LAMBDA0 = 1.0  # initial Levenberg-Marquardt damping on the normalised problem [-]
_LAMBDA_MAX = 1e10  # damping at which a start is given up (a local minimum) [-]


class UnreachableReference(TdcrError):
    """A reference the robot cannot follow.

    Attributes:
        t: Time of the first offending sample [s].
        point: The target there: tip position [m], roll/pitch [rad] or q [rad].
        limit: The limit it breaks, e.g. ``section 2 bend cone``,
            ``motor 3 stroke``, ``motor 5 rate``, ``outside the workspace``.
        violations: Every offending sample found (one when the check stops at
            the first).
    """

    def __init__(self, violation: Violation, violations: tuple[Violation, ...] = ()) -> None:
        self.t = violation.t
        self.point = violation.point
        self.limit = violation.limit
        self.violations = violations or (violation,)
        more = len(self.violations) - 1
        tail = f" ({more} more offending samples)" if more > 0 else ""
        super().__init__(violation.message + tail)


class Violation(NamedTuple):
    """One offending reference sample.

    Attributes:
        t: Time [s].
        kind: ``position``, ``attitude`` or ``configuration``.
        point: Target: tip position [m], roll/pitch [rad], or q [rad].
        limit: The limit broken (see :class:`UnreachableReference`).
        message: The full human-readable message.
    """

    t: float
    kind: str
    point: tuple[float, ...]
    limit: str
    message: str


@dataclass(frozen=True)
class ReachabilityReport:
    """What the check found along a reference.

    Attributes:
        kind: The reference kind.
        times: Sample times (K,) [s].
        q: IK solution (or the given q) per sample (K, 2n) [rad].
        max_position_error: Largest tip position residual [m] (0 if no position task).
        max_attitude_error: Largest roll/pitch residual [rad] (0 if none).
        bend_margin: Per section, min over the path of max_bend - theta [rad].
        stroke_margin: Min over path and motors of stroke - |alpha| [rad].
        peak_motor_rate: Largest motor rate the reference needs [rad/s].
        rate_margin: max_velocity - peak_motor_rate [rad/s].
        violations: Offending samples (empty when reachable).
        elapsed: Wall time of the check [s].
    """

    kind: str
    times: Array
    q: Array
    max_position_error: float
    max_attitude_error: float
    bend_margin: Array
    stroke_margin: float
    peak_motor_rate: float
    rate_margin: float
    violations: tuple[Violation, ...] = ()
    elapsed: float = 0.0

    @property
    def ok(self) -> bool:
        """Whether every sample is reachable."""
        return not self.violations

    def summary(self) -> str:
        """One line for logs and the CLI (margins in deg / rad/s)."""
        bend = ", ".join(f"{math.degrees(m):.1f}" for m in self.bend_margin)
        state = "reachable" if self.ok else f"UNREACHABLE ({len(self.violations)} samples)"
        return (f"{state}: {len(self.times)} samples in {self.elapsed * 1e3:.0f} ms; "
                f"tip error <= {self.max_position_error * 1e3:.2f} mm, "
                f"roll/pitch error <= {math.degrees(self.max_attitude_error):.2f} deg; "
                f"bend margins [{bend}] deg; stroke margin {self.stroke_margin:.2f} rad; "
                f"peak motor rate {self.peak_motor_rate:.2f} rad/s "
                f"(margin {self.rate_margin:.2f})")


def workspace_radius(desc: RobotDescription) -> float:
    """Largest distance of the tip from the base origin: backbone length + tool offset [m]."""
    return desc.total_length + desc.tool_offset


def quick_reject(position: Array, desc: RobotDescription, tol: float = 1e-3) -> str | None:
    """A cheap prefilter: why ``position`` [m] cannot be reached, or None if it may be.

    Args:
        position: Tip target in the base frame [m].
        desc: The robot.
        tol: Distance beyond the reach still accepted [m].
    """
    d = float(np.linalg.norm(position))
    r = workspace_radius(desc)
    if d > r + tol:
        return (f"outside the workspace: {d * 1e3:.1f} mm from the base, beyond the reach "
                f"of {r * 1e3:.1f} mm (backbone length + tool offset)")
    return None


class _Task(NamedTuple):
    pos: Array | None
    rp: Array | None


class _Sol(NamedTuple):
    """One IK result: q [rad], errors [m], [rad], bends [rad], motor angles [rad], task J."""

    q: Array
    ep: float
    er: float
    theta: Array
    alpha: Array
    jac: Array


class ReachabilityChecker:
    """Compiled IK and limit checks for one robot; reuse it across references.

    Args:
        kin: The robot's kinematics.
        desc: Its description (default ``kin.desc``).
        position_tol: Largest tip position residual still reachable [m].
        attitude_tol: Largest roll/pitch residual still reachable [rad].
        limit_margin: Fraction of each limit (bend, stroke, rate) held in
            reserve, e.g. 0.05 to plan within 95 % [-].
        seeds: Size of the workspace cloud used to restart the IK [-].
        max_iterations: Levenberg-Marquardt iterations per start [-].
    """

    def __init__(self, kin: Kinematics, desc: RobotDescription | None = None, *,
                 position_tol: float = 1e-3, attitude_tol: float = math.radians(0.5),
                 limit_margin: float = 0.0, seeds: int = 3000,
                 max_iterations: int = 25) -> None:
        self.kin = kin
        self.desc = desc if desc is not None else kin.desc
        if self.desc.n_q != kin.n_q:
            raise TdcrError(f"description {self.desc.source} has n_q = {self.desc.n_q}, "
                            f"the kinematics {kin.n_q}")
        if not 0.0 <= limit_margin < 1.0:
            raise TdcrError(f"limit_margin = {limit_margin!r} must be in [0, 1)")
        self.position_tol = float(position_tol)
        self.attitude_tol = float(attitude_tol)
        self.max_iterations = int(max_iterations)
        keep = 1.0 - limit_margin
        self.max_bend = np.array([s.max_bend for s in self.desc.sections]) * keep
        self.stroke = self.desc.motors.stroke * keep
        self.max_rate = self.desc.motors.max_velocity * keep
        self.m = np.asarray(kin.motor_matrix, float)
        self._motor_section = [i for i, s in enumerate(self.desc.sections)
                               for _ in range(s.motors)]
        # max |alpha_m| over the bend cones; if within the stroke, strokes never bind
        reach = [sum(float(np.hypot(*row[2 * i: 2 * i + 2])) * self.max_bend[i]
                     for i in range(self.desc.n_sections)) for row in self.m]
        self._stroke_free = max(reach) <= self.stroke
        self._reach = workspace_radius(self.desc)
        mtm = self.m.T @ self.m
        self._w_inv = np.linalg.inv(mtm + 1e-12 * np.eye(kin.n_q))
        self._fk = FastFunction(self._build_eval())
        self._qrate = FastFunction(self._build_rate())
        self._cloud_q, self._tree_p, self._tree_rp = self._build_cloud(seeds)

    # --- construction -------------------------------------------------------------

    def _build_eval(self) -> ca.Function:
        kin = self.kin
        n_q, n = kin.n_q, self.desc.n_sections
        q = ca.SX.sym("q", n_q)
        pd = ca.SX.sym("pd", 3)
        rpd = ca.SX.sym("rpd", 2)
        p, rot = kin.f_tip(q)
        # roll/pitch as in Kinematics.f_rp, from the tip rotation's last row
        rp = ca.vertcat(ca.atan2(rot[2, 1], rot[2, 2]),
                        ca.asin(ca.fmin(ca.fmax(-rot[2, 0], -1.0), 1.0)))
        d = rp - rpd
        err = ca.vertcat(p - pd, ca.atan2(ca.sin(d), ca.cos(d)))  # roll wraps; d err/d rp = 1
        jac = ca.vertcat(ca.jacobian(p, q), ca.jacobian(rp, q))
        theta = ca.vertcat(*[ca.sqrt(q[2 * i] ** 2 + q[2 * i + 1] ** 2) for i in range(n)])
        return ca.Function("reach_eval", [q, pd, rpd], [err, jac, theta],
                           ["q", "pd", "rpd"], ["err", "J", "theta"])

    def _build_rate(self) -> ca.Function:
        """(J (5 x 2n), v (5,), mask (5,)) -> q_dot of least |M q_dot| with J q_dot = v.

        Masked-out rows (mask 0) are no task. A rate along a singular direction
        (z at the straight pose) is dropped by the tiny regularisation: the path
        there is reached to second order, by bending.
        """
        n_q = self.kin.n_q
        jac = ca.SX.sym("J", 5, n_q)
        v = ca.SX.sym("v", 5)
        mask = ca.SX.sym("mask", 5)
        jm = ca.diag(mask) @ jac
        wj = ca.DM(self._w_inv) @ jm.T
        a = jm @ wj
        a = a + (1e-9 * ca.trace(a) + 1e-30) * ca.SX.eye(5)
        qd = wj @ ca.solve(a, mask * v)
        return ca.Function("reach_rate", [jac, v, mask], [qd], ["J", "v", "mask"], ["q_dot"])

    def _build_cloud(self, count: int) -> tuple[Array, cKDTree, cKDTree]:
        rng = np.random.default_rng(12345)
        n = self.desc.n_sections
        rad = np.sqrt(rng.random((count, n))) * self.max_bend  # area-uniform in each cone
        ang = rng.random((count, n)) * 2.0 * math.pi
        qs = np.empty((count, 2 * n))
        qs[:, 0::2] = rad * np.cos(ang)
        qs[:, 1::2] = rad * np.sin(ang)
        qs = np.vstack([np.zeros(2 * n), qs])
        # shrink the configurations that break a stroke back onto it
        peak = np.abs(qs @ self.m.T).max(axis=1)
        qs *= np.minimum(1.0, self.stroke / np.maximum(peak, 1e-12))[:, None]
        p, _ = self.kin.f_tip.map(len(qs))(qs.T)
        rp, _ = self.kin.f_rp.map(len(qs))(qs.T)
        return qs, cKDTree(np.asarray(p).T), cKDTree(np.asarray(rp).T)

    # --- per-sample maths ---------------------------------------------------------

    def _eval(self, q: Array) -> tuple[Array, Array, Array]:
        """Task error (5,), task Jacobian (5, 2n), bends (n,) at ``q`` (buffers: copy)."""
        f = self._fk
        f.args[0][:] = q
        f()
        return f.res[0], f.out(1, (5, self.kin.n_q)), f.res[2]

    def _project(self, q: Array) -> Array:
        """Pull each section back radially into its bend cone (in place)."""
        for i in range(len(self.max_bend)):
            ux, uy = q[2 * i], q[2 * i + 1]
            th = math.hypot(ux, uy)
            if th > self.max_bend[i]:
                k = self.max_bend[i] / th
                q[2 * i] = ux * k
                q[2 * i + 1] = uy * k
        return q

    def _stroke_fraction(self, q: Array, dq: Array) -> float:
        """Largest fraction of ``dq`` that keeps every motor within its stroke [-]."""
        alpha = self.m @ q
        d_alpha = self.m @ dq
        frac = 1.0
        for a, da in zip(alpha, d_alpha, strict=True):
            if abs(a + da) > self.stroke and da != 0.0:
                bound = math.copysign(self.stroke, da)
                frac = min(frac, max((bound - a) / da, 0.0))
        return frac

    def _feasible(self, q: Array) -> bool:
        """Whether a projected q holds the strokes (its cones hold by projection)."""
        return self._stroke_free or float(np.abs(self.m @ q).max()) <= self.stroke + 1e-9

    def _step(self, q: Array, jw: Array, rw: Array, lam: float, theta: Array,
              limits: bool) -> Array:
        """Damped Gauss-Newton step with the limits it presses on held as equalities.

        A section at its bend cone whose free step points outward keeps its
        radial component at zero (then :meth:`_project` retracts onto the
        circle); a motor at its stroke whose step would go beyond is held
        likewise. Repeated until no further limit is pressed.
        """
        n_q = self.kin.n_q
        h = jw.T @ jw
        h[np.diag_indices(n_q)] += lam
        g = jw.T @ rw
        dq = np.asarray(-np.linalg.solve(h, g), dtype=np.float64)
        if not limits:
            return dq
        alpha = self.m @ q
        rows: list[Array] = []
        held: set[tuple[str, int]] = set()
        for _ in range(len(theta) + len(alpha) + 1):
            added = False
            for i, (th, tm) in enumerate(zip(theta, self.max_bend, strict=True)):
                if ("c", i) in held or th < tm * (1.0 - 1e-9) or th == 0.0:
                    continue
                nx, ny = q[2 * i] / th, q[2 * i + 1] / th
                if nx * dq[2 * i] + ny * dq[2 * i + 1] > 0.0:
                    row = np.zeros(n_q)
                    row[2 * i], row[2 * i + 1] = nx, ny
                    rows.append(row)
                    held.add(("c", i))
                    added = True
            for j, a in enumerate(() if self._stroke_free else alpha):
                if ("s", j) in held or abs(a) < self.stroke * (1.0 - 1e-9):
                    continue
                if math.copysign(1.0, a) * float(self.m[j] @ dq) > 0.0:
                    rows.append(self.m[j].copy())
                    held.add(("s", j))
                    added = True
            if not added:
                break
            a_eq = np.array(rows)
            k = len(rows)
            kkt = np.zeros((n_q + k, n_q + k))
            kkt[:n_q, :n_q] = h
            kkt[:n_q, n_q:] = a_eq.T
            kkt[n_q:, :n_q] = a_eq
            rhs = np.concatenate([-g, np.zeros(k)])
            dq = np.linalg.lstsq(kkt, rhs, rcond=1e-12)[0][:n_q].astype(np.float64)
        return dq

    def _solve(self, q0: Array, task: _Task, limits: bool = True) -> _Sol:
        """Projected Levenberg-Marquardt from ``q0``: iterates stay inside the limits.

        The cost is the task error over its tolerance, squared; a step is kept
        only if it lowers the cost. Returns the final iterate with its errors,
        bends, motor angles and task Jacobian.
        """
        use_p, use_r = task.pos is not None, task.rp is not None
        f = self._fk
        f.args[1][:] = task.pos if use_p else 0.0
        f.args[2][:] = task.rp if use_r else 0.0
        sel = ([0, 1, 2] if use_p else []) + ([3, 4] if use_r else [])
        wts = np.array([1.0 / self.position_tol] * 3 * use_p + [1.0 / self.attitude_tol] * 2
                       * use_r)
        q = q0.copy()
        if limits:
            self._project(q)
            if not self._feasible(q):
                q = np.zeros(self.kin.n_q)
        err, jac, theta = self._eval(q)
        rw, jw, th = err[sel] * wts, jac[sel] * wts[:, None], theta.copy()
        cost = float(rw @ rw)
        sol = self._sol(q, err, jac, th, use_p, use_r)
        lam = _LAMBDA0
        for _ in range(self.max_iterations):
            if self._converged(sol) or lam > _LAMBDA_MAX:
                break
            dq = self._step(q, jw, rw, lam, th, limits)
            big = float(np.abs(dq).max())
            if big > _MAX_STEP:
                dq *= _MAX_STEP / big
            if limits and not self._stroke_free:
                dq *= self._stroke_fraction(q, dq)
            q_new = q + dq
            if limits:
                self._project(q_new)
                if not self._feasible(q_new):
                    lam *= 4.0
                    continue
            err, jac, theta = self._eval(q_new)
            rw_new = err[sel] * wts
            c_new = float(rw_new @ rw_new)
            if c_new < cost:
                q, cost, rw, jw, th = q_new, c_new, rw_new, jac[sel] * wts[:, None], theta.copy()
                sol = self._sol(q, err, jac, th, use_p, use_r)
                lam = max(lam / 3.0, 1e-9)
            else:
                lam *= 4.0
        return sol

    def _sol(self, q: Array, err: Array, jac: Array, theta: Array, use_p: bool,
             use_r: bool) -> _Sol:
        ep = math.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2) if use_p else 0.0
        er = max(abs(err[3]), abs(err[4])) if use_r else 0.0
        return _Sol(q.copy(), ep, er, theta.copy(), self.m @ q, jac.copy())

    def _converged(self, sol: _Sol) -> bool:
        return sol.ep <= 0.05 * self.position_tol and sol.er <= 0.05 * self.attitude_tol

    def _violation(self, theta: Array, alpha: Array) -> float:
        """Largest excess over a bend cone or a stroke [rad] (0 if none)."""
        v1 = float((theta - self.max_bend).max())
        v2 = float(np.abs(alpha).max()) - self.stroke
        return max(v1, v2, 0.0)

    def _ok(self, sol: _Sol) -> bool:
        return (sol.ep <= self.position_tol and sol.er <= self.attitude_tol
                and self._violation(sol.theta, sol.alpha) <= _LIMIT_TOL)

    def _score(self, sol: _Sol) -> float:
        return sol.ep / self.position_tol + sol.er / self.attitude_tol

    def _seeds(self, task: _Task, k: int = 8) -> Array:
        k = min(k, len(self._cloud_q))
        if task.pos is not None:
            _, idx = self._tree_p.query(task.pos, k=k)
        else:
            _, idx = self._tree_rp.query(task.rp, k=k)
        return self._cloud_q[np.atleast_1d(idx)]

    def _task_rows(self, sol: _Sol, task: _Task, smp: ReferenceSample) -> tuple[Array, Array]:
        rows, vel = [], []
        if task.pos is not None and smp.velocity is not None:
            rows.append(sol.jac[:3])
            vel.append(smp.velocity)
        if task.rp is not None and smp.roll_pitch_rate is not None:
            rows.append(sol.jac[3:])
            vel.append(smp.roll_pitch_rate)
        if not rows:
            return np.zeros((0, self.kin.n_q)), np.zeros(0)
        return np.vstack(rows), np.concatenate(vel)

    def _q_rate(self, sol: _Sol, task: _Task, smp: ReferenceSample) -> Array:
        """The q_dot [rad/s] of least motor-space 2-norm |M q_dot| that gives the task rate."""
        f = self._qrate
        f.args[0][:] = sol.jac.ravel(order="F")
        v, mask = f.args[1], f.args[2]
        mask[:] = 0.0
        v[:] = 0.0
        if task.pos is not None and smp.velocity is not None:
            v[:3] = smp.velocity
            mask[:3] = 1.0
        if task.rp is not None and smp.roll_pitch_rate is not None:
            v[3:] = smp.roll_pitch_rate
            mask[3:] = 1.0
        f()
        return f.res[0].copy()

    def _exact_rate(self, sol: _Sol, task: _Task, smp: ReferenceSample,
                    qd: Array) -> tuple[float, Array]:
        """min over q_dot of max |M q_dot| s.t. J q_dot = J qd (a linear program).

        ``qd`` is the least-norm solution, so the right-hand side is the
        attainable part of the task rate.
        """
        jac, _ = self._task_rows(sol, task, smp)
        v = jac @ qd
        nq, nm = self.kin.n_q, len(self.m)
        c = np.zeros(nq + 1)
        c[-1] = 1.0
        a_ub = np.block([[self.m, -np.ones((nm, 1))], [-self.m, -np.ones((nm, 1))]])
        a_eq = np.hstack([jac, np.zeros((jac.shape[0], 1))])
        res = linprog(c, A_ub=a_ub, b_ub=np.zeros(2 * nm), A_eq=a_eq, b_eq=v,
                      bounds=[(None, None)] * nq + [(0, None)], method="highs")
        if res.status != 0:
            return math.inf, np.full(nm, math.inf)
        return float(res.x[-1]), self.m @ res.x[:nq]

    def _track(self, q_guess: Array, task: _Task) -> _Sol:
        """IK for one sample: warm start, then the nearest workspace-cloud seeds."""
        sol = self._solve(q_guess, task)
        if self._ok(sol):
            return sol
        for seed in self._seeds(task):
            cand = self._solve(seed, task)
            if self._ok(cand):
                return cand
            if self._score(cand) < self._score(sol):
                sol = cand
        return sol

    # --- the check ----------------------------------------------------------------

    def check(self, reference: Reference, dt_check: float = 0.05,
              raise_on_failure: bool = True) -> ReachabilityReport:
        """Check a reference over its whole duration.

        Args:
            reference: The reference.
            dt_check: Sampling interval [s] (the end time is always included).
            raise_on_failure: Raise at the first offending sample; otherwise
                collect every offending sample into the report.

        Returns:
            The report (``report.ok`` tells whether it is reachable).

        Raises:
            UnreachableReference: At the first offending sample, naming the
                time, the point and the limit (with ``raise_on_failure``).
        """
        t_start = time.perf_counter()
        if not (math.isfinite(dt_check) and dt_check > 0.0):
            raise TdcrError(f"dt_check = {dt_check!r} must be > 0 [s]")
        k = max(int(math.ceil(reference.duration / dt_check - 1e-9)), 1)
        times = np.linspace(0.0, reference.duration, k + 1)
        n_q = self.kin.n_q
        qs = np.zeros((len(times), n_q))
        bend_margin = self.max_bend.copy()
        stroke_margin = self.stroke
        peak_rate = 0.0
        max_ep = max_er = 0.0
        violations: list[Violation] = []
        q_prev = np.zeros(n_q)  # the robot starts straight
        qd_prev = np.zeros(n_q)
        h = float(times[1] - times[0]) if len(times) > 1 else 0.0

        def fail(v: Violation) -> None:
            if raise_on_failure:
                raise UnreachableReference(v)
            violations.append(v)

        prev_ok = False  # whether the previous sample gave a valid q (for differences)
        for i, t in enumerate(times):
            t = float(t)
            smp = reference.sample(t)
            if reference.kind == "configuration":
                q, theta, alpha, rates, ok = self._configuration(t, smp, fail)
            else:
                task = _Task(smp.position, smp.roll_pitch)
                if task.pos is None and task.rp is None:
                    raise TdcrError(f"{reference.kind} reference gave neither position nor "
                                    f"roll/pitch at t = {t:.3f} s")
                if task.pos is not None and (
                        math.sqrt(float(task.pos @ task.pos)) > self._reach + self.position_tol):
                    why = quick_reject(task.pos, self.desc, self.position_tol)
                    if why is not None:
                        fail(self._violation_msg(t, smp, "outside the workspace", why))
                        qs[i] = q_prev
                        prev_ok = False
                        continue
                step = h * qd_prev  # first-order prediction, unless it leaps (near singular)
                if float(np.abs(step).max()) > _MAX_PREDICT:
                    step = 0.0 * step
                sol = self._track(q_prev + step, task)
                ok = self._ok(sol)
                if not ok:
                    fail(self._explain(t, smp, task, sol))
                q, theta, alpha = sol.q, sol.theta, sol.alpha
                max_ep, max_er = max(max_ep, sol.ep), max(max_er, sol.er)
                qd_prev = self._q_rate(sol, task, smp)
                rates = self.m @ qd_prev
                # Near a singularity the instantaneous rate overstates what the path
                # needs; the rate along the IK path is the other witness: keep the lower.
                if prev_ok:
                    fd = self.m @ (q - q_prev) / h
                    if float(np.abs(fd).max()) < float(np.abs(rates).max()):
                        rates = fd
                if float(np.abs(rates).max()) > self.max_rate:
                    _, exact = self._exact_rate(sol, task, smp, qd_prev)
                    if float(np.abs(exact).max()) < float(np.abs(rates).max()):
                        rates = exact
            qs[i] = q
            q_prev = q
            prev_ok = ok
            bend_margin = np.minimum(bend_margin, self.max_bend - theta)
            stroke_margin = min(stroke_margin, self.stroke - float(np.abs(alpha).max()))
            if not ok:
                continue  # the rate at a point that is not reached means nothing
            peak = float(np.abs(rates).max())
            peak_rate = max(peak_rate, peak)
            if peak > self.max_rate * (1.0 + 1e-9):
                fail(self._rate_violation(t, smp, rates))
        return ReachabilityReport(
            kind=reference.kind, times=times, q=qs, max_position_error=max_ep,
            max_attitude_error=max_er, bend_margin=bend_margin, stroke_margin=stroke_margin,
            peak_motor_rate=peak_rate, rate_margin=self.max_rate - peak_rate,
            violations=tuple(violations), elapsed=time.perf_counter() - t_start)

    def _configuration(self, t: float, smp: ReferenceSample, fail: Callable[[Violation], None]
                       ) -> tuple[Array, Array, Array, Array, bool]:
        n_q = self.kin.n_q
        if smp.q is None:
            raise TdcrError(f"configuration reference gave no q at t = {t:.3f} s")
        q = np.asarray(smp.q, float)
        if q.shape != (n_q,):
            raise TdcrError(f"configuration reference gives q of {q.size} entries at "
                            f"t = {t:.3f} s; the robot has n_q = {n_q}")
        theta = np.hypot(q[0::2], q[1::2])
        alpha = self.m @ q
        ok = self._violation(theta, alpha) <= _LIMIT_TOL
        if not ok:
            fail(self._limit_violation(t, smp, theta, alpha))
        rates = self.m @ smp.q_rate if smp.q_rate is not None else np.zeros(len(self.m))
        return q, theta, alpha, rates, ok

    # --- messages -----------------------------------------------------------------

    @staticmethod
    def _point(smp: ReferenceSample) -> tuple[str, tuple[float, ...]]:
        parts: list[str] = []
        point: tuple[float, ...] = ()
        if smp.position is not None:
            x, y, z = (float(v) for v in smp.position * 1e3)
            parts.append(f"tip position ({x:.1f}, {y:.1f}, {z:.1f}) mm")
            point += tuple(float(v) for v in smp.position)
        if smp.roll_pitch is not None:
            r, p = (math.degrees(float(v)) for v in smp.roll_pitch)
            parts.append(f"tip roll/pitch ({r:.1f}, {p:.1f}) deg")
            point += tuple(float(v) for v in smp.roll_pitch)
        if smp.q is not None and not parts:
            parts.append("q = [" + ", ".join(f"{math.degrees(float(v)):.1f}" for v in smp.q)
                         + "] deg")
            point += tuple(float(v) for v in smp.q)
        return " and ".join(parts), point

    def _violation_msg(self, t: float, smp: ReferenceSample, limit: str,
                       detail: str) -> Violation:
        what, point = self._point(smp)
        kind = ("position" if smp.position is not None else
                "attitude" if smp.roll_pitch is not None else "configuration")
        msg = f"unreachable reference at t = {t:.3f} s: {what}: {detail}"
        return Violation(t, kind, point, limit, msg)

    def _limit_names(self, theta: Array, alpha: Array, tight: float) -> list[tuple[str, str]]:
        out = []
        for i, (th, tm) in enumerate(zip(theta, self.max_bend, strict=True)):
            if th >= tm - tight:
                out.append((f"section {i + 1} bend cone",
                            f"section {i + 1} bend cone (sections[{i}], max_bend "
                            f"{math.degrees(tm):.1f} deg)"))
        for j, a in enumerate(alpha):
            if abs(a) >= self.stroke - tight:
                out.append((f"motor {j + 1} stroke",
                            f"motor {j + 1} stroke (motors[{j}], section "
                            f"{self._motor_section[j] + 1}, +-{self.stroke:.2f} rad)"))
        return out

    def _explain(self, t: float, smp: ReferenceSample, task: _Task, sol: _Sol) -> Violation:
        """Name why the best solution misses: the limits it presses on, or the workspace."""
        gap = self._gap(task, sol)
        # Would the target be reached with the bend and stroke limits ignored?
        relaxed = [self._solve(s, task, limits=False) for s in (sol.q, *self._seeds(task, 3))]
        hit = [r for r in relaxed if r.ep <= self.position_tol and r.er <= self.attitude_tol]
        if not hit:
            return self._violation_msg(
                t, smp, "outside the workspace",
                f"outside the workspace: no configuration reaches it even ignoring the bend "
                f"and stroke limits; the closest point found is {gap}")
        active = (self._limit_names(sol.theta, sol.alpha, 1e-3)
                  or self._limit_names(hit[0].theta, hit[0].alpha, 0.0))
        names = [a[1] for a in active]
        others = names[1:4] + ([f"{len(names) - 4} more"] if len(names) > 4 else [])
        detail = f"breaks the {names[0]}" + (
            f" (also at its limit: {'; '.join(others)})" if others else "")
        return self._violation_msg(t, smp, active[0][0],
                                   f"{detail}; the closest point found is {gap}")

    def _gap(self, task: _Task, sol: _Sol) -> str:
        parts = []
        if task.pos is not None:
            parts.append(f"{sol.ep * 1e3:.1f} mm away")
        if task.rp is not None:
            parts.append(f"{math.degrees(sol.er):.2f} deg off in roll/pitch")
        return " and ".join(parts)

    def _limit_violation(self, t: float, smp: ReferenceSample, theta: Array,
                         alpha: Array) -> Violation:
        over = [(th - tm, f"section {i + 1} bend cone",
                 f"section {i + 1} bend cone (sections[{i}]): theta {math.degrees(th):.1f} deg "
                 f"> max_bend {math.degrees(tm):.1f} deg")
                for i, (th, tm) in enumerate(zip(theta, self.max_bend, strict=True))]
        over += [(abs(a) - self.stroke, f"motor {j + 1} stroke",
                  f"motor {j + 1} stroke (motors[{j}], section {self._motor_section[j] + 1}): "
                  f"|alpha| {abs(a):.2f} rad > {self.stroke:.2f} rad")
                 for j, a in enumerate(alpha)]
        worst = max(over, key=lambda o: o[0])
        return self._violation_msg(t, smp, worst[1], f"breaks the {worst[2]}")

    def _rate_violation(self, t: float, smp: ReferenceSample, rates: Array) -> Violation:
        j = int(np.argmax(np.abs(rates)))
        speed = ""
        if smp.velocity is not None:
            speed = f" moving at {float(np.linalg.norm(smp.velocity)) * 1e3:.1f} mm/s"
        elif smp.roll_pitch_rate is not None:
            speed = (f" turning at {math.degrees(float(np.max(np.abs(smp.roll_pitch_rate)))):.1f}"
                     f" deg/s")
        need = "an unbounded rate (singular)" if not math.isfinite(rates[j]) else (
            f"{abs(float(rates[j])):.2f} rad/s")
        v = self._violation_msg(
            t, smp, f"motor {j + 1} rate",
            f"too fast{speed}: breaks the motor {j + 1} rate limit (motors[{j}], section "
            f"{self._motor_section[j] + 1}): needs {need}, max_velocity "
            f"{self.max_rate:.2f} rad/s")
        return v


_CHECKERS: weakref.WeakKeyDictionary[Kinematics, ReachabilityChecker] = (
    weakref.WeakKeyDictionary())


def check_reachable(reference: Reference, kin: Kinematics, desc: RobotDescription | None = None,
                    dt_check: float = 0.05, raise_on_failure: bool = True
                    ) -> ReachabilityReport:
    """Check that the robot can follow ``reference`` before anything moves.

    The compiled IK is built once per :class:`Kinematics` and cached.

    Args:
        reference: The reference.
        kin: The robot's kinematics.
        desc: Its description (default ``kin.desc``; must match it).
        dt_check: Sampling interval [s].
        raise_on_failure: Raise at the first offending sample (default), or
            return a report listing every offending sample.

    Returns:
        The report.

    Raises:
        UnreachableReference: Naming the time [s], the point (mm / deg) and the
            limit it breaks.
    """
    checker = _CHECKERS.get(kin)
    if checker is None or (desc is not None and desc is not checker.desc):
        checker = ReachabilityChecker(kin, desc)
        if desc is None or desc is kin.desc:
            _CHECKERS[kin] = checker
    return checker.check(reference, dt_check, raise_on_failure)
