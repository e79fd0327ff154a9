"""QP differential inverse kinematics over the PCC parameters (DESIGN section 4).

Each control tick solves, over the configuration step dq (2n entries),

    min  sum_tasks |W_t (J_t dq - e_t)|^2
    s.t. polygonal bend cone on u_i + du_i (q_cmd's sections)
         |dq| <= q_dot_max dt                       configuration rate
         alpha_min <= M (q_cmd + dq) <= alpha_max   motor stroke
         |M dq| <= alpha_dot_max dt                 motor rate

with e = dt x_d_dot + K (x_d - x_hat): the tasks close the loop on the
*estimate* (J at q_hat, x_hat measured or FK(q_hat)), while the limits apply
to the *command* q_cmd, which integrates dq. Under payload q_hat differs from
q_cmd, and that integral is what compensates the sag. A command found
outside a position limit (cone, stroke) is only asked back at a recovery
rate, so the QP stays feasible.

The structure follows mink: :class:`Task` objects return residual pieces
(J, e, W) and :class:`Limit` objects return constraint rows (A, l, u), as
CasADi expressions of one symbolic :class:`QpContext`. :class:`IkSolver`
stacks them once into a single function (the tip Jacobians of
:class:`~estimation.kinematics.Kinematics` inlined, compiled to C when a
compiler is found) and one fixed-sparsity OSQP problem; each tick only P, q,
l and u are updated in place and the solve is warm-started.

Accuracy, including the Jacobian's null space (NOTES.md: at default
tolerances OSQP can be off by the box size there):

- the solver variable is z = dq / s with s = q_dot_max dt (the rate box is
  |z| <= 1), rows are normalised in z-space (coinciding rows merged) and the
  cost is divided by its largest diagonal entry, so tolerances are fractions
  of one tick's reach;
- polishing is always on, and an auxiliary variable pinned to 0 keeps its
  active set non-empty, so it runs on every tick (see :class:`IkSolver`);
- a polish is accepted only with zero residuals (the dual one down to the
  KKT solve's roundoff, ``OsqpTuning.polish_dual_tolerance``) and
  complementarity; else ADMM goes on at 1e-7 and polishes again (0.1 % of ticks on a 5 cm circle,
  1 % on a 15 cm one that keeps the rate limits active); an answer that still
  breaks a limit by a hair is scaled back toward dq = 0 (``scaled_back``);
- the default tasks carry a posture term, which keeps the null space
  curvature about 5e-4 of the largest.

Measured on a 5 cm circle (``bench/ik_cost.py --accuracy``) against an exact
active-set solve: 2e-15 rad with the position task, 2e-9 rad with roll/pitch
too (the 1e-6 solver margin); without polishing 1.6e-3 rad at eps 1e-3 and
7e-6 rad at eps 1e-5. With damping in place of the posture term, polishing
misses often (retries on 8-40 % of ticks) and errors reach 2e-4 rad.

Safety: limits are shrunk by a small margin for the solver, and every answer
is checked against the unshrunk limits before it is accepted, so a command
never leaves them whatever OSQP returns. A tick whose answer is not accepted
holds the last command (dq = 0), sets ``ok`` False and is counted.
"""

from __future__ import annotations

import math
import signal
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from estimation.compiled import FastFunction, compile_native
from estimation.kinematics import Kinematics
from hardware.errors import ConfigError, SolverError
from hardware.messages import Pose

Array = NDArray[np.float64]
Expr = ca.SX | ca.DM  # symbolic or constant CasADi expression

# Status codes beyond OSQP's own (1..11), recorded for every solve.
_OSQP_STATUS = {int(s.value): s.name.removeprefix("OSQP_").lower() for s in osqp.SolverStatus}
STATUS_NONFINITE = 20  # an input the QP uses was NaN or inf
STATUS_EMPTY_BOUNDS = 21  # some row has lower > upper before solving
STATUS_LIMIT_VIOLATION = 22  # the solver's answer breaks a limit beyond tolerance
STATUS_INACCURATE = 23  # solved_inaccurate with residuals beyond the accepted bound
STATUS_UPDATE_ERROR = 24  # OSQP refused the data update
STATUS_SCALED_BACK = 25  # accepted: a slightly infeasible answer pulled back toward dq = 0
STATUS_NAMES = {
    **_OSQP_STATUS,
    STATUS_NONFINITE: "nonfinite_input",
    STATUS_EMPTY_BOUNDS: "empty_bounds",
    STATUS_LIMIT_VIOLATION: "limit_violation",
    STATUS_INACCURATE: "inaccurate_rejected",
    STATUS_UPDATE_ERROR: "update_error",
    STATUS_SCALED_BACK: "scaled_back",
}
#: Where the task Jacobians are evaluated: at the estimate q_hat (DESIGN 4) or at q_cmd.
JACOBIAN_AT = ("estimate", "command")

_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED.value)
_SOLVED_INACCURATE = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE.value)
_SIGINT = int(osqp.SolverStatus.OSQP_SIGINT.value)


class IkReference(NamedTuple):
    """What the tasks track at this tick (fields a task does not use may be None).

    Attributes:
        position: Tip position target (3,) [m].
        velocity: Tip velocity feed-forward (3,) [m/s]; None means zero.
        roll_pitch: Tip roll and pitch target (2,) [rad].
        roll_pitch_rate: Roll/pitch rate feed-forward (2,) [rad/s]; None means zero.
    """

    position: Array | None = None
    velocity: Array | None = None
    roll_pitch: Array | None = None
    roll_pitch_rate: Array | None = None


class IkResult(NamedTuple):
    """The outcome of one IK tick.

    Attributes:
        dq: Configuration step actually applied (zero on failure) [rad].
        q_cmd: The new commanded configuration q_cmd + dq [rad].
        status: Solver status name (``solved`` or why the tick was held).
        solve_time_s: Wall time of the OSQP solve (and retry, if any) with the
            acceptance check of its answer [s].
        step_time_s: Wall time of the whole step, Jacobians included [s].
        ok: Whether the step was accepted; False means the last command is held.
        iterations: ADMM iterations [-].
        polished: Whether OSQP's polishing succeeded (exact active-set answer).
        code: Numeric status (OSQP's, or one of the ``STATUS_*`` codes here).
    """

    dq: Array
    q_cmd: Array
    status: str
    solve_time_s: float
    step_time_s: float
    ok: bool
    iterations: int
    polished: bool
    code: int = 1


@dataclass(frozen=True)
class QpContext:
    """Symbolic quantities the tasks and limits are written in.

    Attributes:
        kin: The kinematics.
        dt: Control period [s].
        n: Configuration size [-].
        q_hat: Estimated configuration (n,) [rad].
        q_cmd: Commanded configuration (n,) [rad].
        tip_position: Tip position estimate (3,) [m]: measured, or FK(q_hat).
        tip_roll_pitch: Tip roll/pitch estimate (2,) [rad]: measured, or f_rp(q_hat).
        jac_position: Tip position Jacobian at q_hat (3, n) [m/rad].
        jac_roll_pitch: Roll/pitch Jacobian at q_hat (2, n) [rad/rad].
        ref_position: Reference tip position (3,) [m].
        ref_velocity: Reference tip velocity (3,) [m/s].
        ref_roll_pitch: Reference roll/pitch (2,) [rad].
        ref_roll_pitch_rate: Reference roll/pitch rate (2,) [rad/s].
    """

    kin: Kinematics
    dt: float
    n: int
    q_hat: ca.SX
    q_cmd: ca.SX
    tip_position: ca.SX
    tip_roll_pitch: ca.SX
    jac_position: ca.SX
    jac_roll_pitch: ca.SX
    ref_position: ca.SX
    ref_velocity: ca.SX
    ref_roll_pitch: ca.SX
    ref_roll_pitch_rate: ca.SX


class TaskResidual(NamedTuple):
    """A task's pieces: its cost is |diag(weight) (jacobian dq - error)|^2.

    Attributes:
        jacobian: (rows, n) expression.
        error: (rows,) expression, the desired J dq this tick.
        weight: (rows,) weights [1/unit of the residual].
    """

    jacobian: ca.SX
    error: ca.SX
    weight: Array


class LimitRows(NamedTuple):
    """A limit's pieces: lower <= matrix @ dq <= upper.

    Attributes:
        matrix: Constant (rows, n) matrix (the sparsity pattern is fixed).
        lower: (rows,) expression; -inf allowed.
        upper: (rows,) expression; +inf allowed.
    """

    matrix: Array
    lower: Expr
    upper: Expr


def _weights(value: float | Sequence[float], rows: int, owner: str) -> Array:
    w = np.broadcast_to(np.asarray(value, float), (rows,)).copy()
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ConfigError(owner, "weight", value, f"finite and >= 0, scalar or {rows} entries")
    return w


def _gain(gain: float, owner: str) -> float:
    if not (math.isfinite(gain) and gain >= 0):
        raise ConfigError(owner, "gain", gain, "finite and >= 0 [1/s]")
    return float(gain)


def _positive(value: float, owner: str, key: str, unit: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(owner, key, value, f"finite and > 0 [{unit}]")
    return float(value)


class Task(ABC):
    """A least-squares objective term, written against a :class:`QpContext`."""

    name: str = "task"

    @abstractmethod
    def residual(self, ctx: QpContext) -> TaskResidual:
        """Return the task's Jacobian, desired step and weights."""

    def cost(self, ctx: QpContext) -> tuple[ca.SX, ca.SX]:
        """The task's QP pieces (P, q) in OSQP form 1/2 dq^T P dq + q^T dq.

        Expanding |W (J dq - e)|^2 gives P = 2 J^T W^2 J and q = -2 J^T W^2 e.
        """
        r = self.residual(ctx)
        w2 = ca.diag(ca.DM(r.weight**2))
        return 2.0 * r.jacobian.T @ w2 @ r.jacobian, -2.0 * r.jacobian.T @ w2 @ r.error


class TipPositionTask(Task):
    """Tip position tracking: 3 rows, e = dt v_d + K (p_d - p_hat).

    Args:
        weight: Weight per axis [1/m] (scalar or 3 entries).
        gain: Closed-loop gain [1/s]; K = min(gain dt, 1).
    """

    name = "tip_position"

    def __init__(self, weight: float | Sequence[float] = 1.0e3, gain: float = 50.0) -> None:
        self.weight = _weights(weight, 3, self.name)
        self.gain = _gain(gain, self.name)

    def residual(self, ctx: QpContext) -> TaskResidual:
        """Position Jacobian at q_hat and the closed-loop desired displacement [m]."""
        k = min(self.gain * ctx.dt, 1.0)
        err = ctx.dt * ctx.ref_velocity + k * (ctx.ref_position - ctx.tip_position)
        return TaskResidual(ctx.jac_position, err, self.weight)


class TipAttitudeTask(Task):
    """Tip roll/pitch tracking: 2 rows, via ``Kinematics.f_rp``.

    Args:
        weight: Weight per angle [1/rad] (scalar or 2 entries).
        gain: Closed-loop gain [1/s]; K = min(gain dt, 1).
    """

    name = "tip_attitude"

    def __init__(self, weight: float | Sequence[float] = 1.0e2, gain: float = 50.0) -> None:
        self.weight = _weights(weight, 2, self.name)
        self.gain = _gain(gain, self.name)

    def residual(self, ctx: QpContext) -> TaskResidual:
        """Roll/pitch Jacobian at q_hat and the desired angle change [rad]."""
        k = min(self.gain * ctx.dt, 1.0)
        d = ctx.ref_roll_pitch - ctx.tip_roll_pitch
        d = ca.atan2(ca.sin(d), ca.cos(d))  # shortest way round for roll
        return TaskResidual(ctx.jac_roll_pitch, ctx.dt * ctx.ref_roll_pitch_rate + k * d,
                            self.weight)


class PostureTask(Task):
    """Pull the command toward a posture: J = I, e = K (q_target - q_cmd).

    Resolves the redundancy (2n variables, at most 5 task rows).

    Args:
        weight: Weight per entry [1/rad] (scalar or n entries).
        gain: Gain [1/s]; K = min(gain dt, 1).
        target: Posture (n,) [rad]; None is the straight pose.
    """

    name = "posture"

    def __init__(
        self, weight: float | Sequence[float] = 10.0, gain: float = 1.0,
        target: Sequence[float] | None = None,
    ) -> None:
        self._weight = weight
        self.gain = _gain(gain, self.name)
        self.target = None if target is None else np.asarray(target, float)

    def residual(self, ctx: QpContext) -> TaskResidual:
        """Identity Jacobian and the step toward the posture [rad]."""
        target = np.zeros(ctx.n) if self.target is None else self.target
        if target.shape != (ctx.n,):
            raise ConfigError(self.name, "target", target.tolist(), f"{ctx.n} entries [rad]")
        k = min(self.gain * ctx.dt, 1.0)
        return TaskResidual(ca.SX.eye(ctx.n), k * (ca.DM(target) - ctx.q_cmd),
                            _weights(self._weight, ctx.n, self.name))


class DampingTask(Task):
    """Levenberg-Marquardt damping lambda |dq|^2 with lambda = weight^2.

    Args:
        weight: Weight per entry [1/rad] (scalar or n entries).
    """

    name = "damping"

    def __init__(self, weight: float | Sequence[float] = 1.0) -> None:
        self._weight = weight

    def residual(self, ctx: QpContext) -> TaskResidual:
        """Identity Jacobian, zero desired step."""
        return TaskResidual(ca.SX.eye(ctx.n), ca.SX.zeros(ctx.n),
                            _weights(self._weight, ctx.n, self.name))


class Limit(ABC):
    """A set of linear inequality rows on dq, written against a :class:`QpContext`."""

    name: str = "limit"

    @abstractmethod
    def rows(self, ctx: QpContext) -> LimitRows:
        """Return the limit's constant matrix and its bounds this tick."""


def _recovering(lower: Expr, upper: Expr, step: float) -> tuple[Expr, Expr]:
    # A command already outside a position limit is only asked to come back at
    # ``step`` per tick, so the QP stays feasible instead of failing forever.
    return ca.fmin(lower, step), ca.fmax(upper, -step)


class BendConeLimit(Limit):
    """Polygonal inner bend cone per section on the commanded configuration.

    For facet angles beta_k = 2 pi k / K, each section i must satisfy
    cos(beta_k)(u_x + du_x) + sin(beta_k)(u_y + du_y) <= theta_max_i cos(pi/K):
    the polygon inscribed in the circle |u_i| <= theta_max_i.

    Args:
        facets: Number of facets K (>= 3).
        recovery: Speed at which a command outside the polygon is brought
            back [rad/s].
    """

    name = "bend_cone"

    def __init__(self, facets: int = 16, recovery: float = 0.5) -> None:
        if facets < 3:
            raise ConfigError(self.name, "facets", facets, "an integer >= 3")
        self.facets = int(facets)
        self.recovery = _positive(recovery, self.name, "recovery", "rad/s")

    def polygon(self, theta_max: float) -> tuple[Array, float]:
        """Facet normals (K, 2) and the facet offset theta_max cos(pi/K) [rad]."""
        beta = 2.0 * math.pi * np.arange(self.facets) / self.facets
        return np.stack([np.cos(beta), np.sin(beta)], axis=1), theta_max * math.cos(
            math.pi / self.facets)

    def rows(self, ctx: QpContext) -> LimitRows:
        """K rows per section on (du_x, du_y)."""
        mats, lows, ups = [], [], []
        for i, sec in enumerate(ctx.kin.desc.sections):
            normals, offset = self.polygon(sec.max_bend)
            a = np.zeros((self.facets, ctx.n))
            a[:, 2 * i : 2 * i + 2] = normals
            gap = offset - ca.DM(normals) @ ctx.q_cmd[2 * i : 2 * i + 2]
            lo, up = _recovering(ca.DM.ones(self.facets) * -ca.inf, gap, self.recovery * ctx.dt)
            mats.append(a)
            lows.append(lo)
            ups.append(up)
        return LimitRows(np.vstack(mats), ca.vertcat(*lows), ca.vertcat(*ups))


class ConfigRateLimit(Limit):
    """Box |dq| <= q_dot_max dt on the configuration step.

    Args:
        q_dot_max: Rate limit [rad/s] (scalar or n entries).
    """

    name = "config_rate"

    def __init__(self, q_dot_max: float | Sequence[float] = 2.0) -> None:
        v = np.atleast_1d(np.asarray(q_dot_max, float))
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ConfigError(self.name, "q_dot_max", q_dot_max, "finite and > 0 [rad/s]")
        self.q_dot_max = v

    def step_bound(self, n: int, dt: float) -> Array:
        """Largest |dq| per entry in one tick (n,) [rad]."""
        return np.broadcast_to(self.q_dot_max, (n,)) * dt

    def rows(self, ctx: QpContext) -> LimitRows:
        """Identity rows with bounds +-q_dot_max dt."""
        b = ca.DM(self.step_bound(ctx.n, ctx.dt))
        return LimitRows(np.eye(ctx.n), -b, b)


class MotorStrokeLimit(Limit):
    """Motor stroke: -stroke <= M (q_cmd + dq) <= stroke, alpha = M q.

    Args:
        stroke: Stroke [rad]; None takes ``desc.motors.stroke``.
        recovery: Motor speed at which a command outside the stroke is
            brought back [rad/s].
    """

    name = "motor_stroke"

    def __init__(self, stroke: float | None = None, recovery: float = 1.0) -> None:
        self.stroke = None if stroke is None else _positive(stroke, self.name, "stroke", "rad")
        self.recovery = _positive(recovery, self.name, "recovery", "rad/s")

    def rows(self, ctx: QpContext) -> LimitRows:
        """One row per motor: the motor map M."""
        m = ctx.kin.motor_matrix
        stroke = ctx.kin.desc.motors.stroke if self.stroke is None else self.stroke
        alpha = ca.DM(m) @ ctx.q_cmd
        lo, up = _recovering(-stroke - alpha, stroke - alpha, self.recovery * ctx.dt)
        return LimitRows(m, lo, up)


class MotorRateLimit(Limit):
    """Motor rate: |M dq| <= alpha_dot_max dt.

    Args:
        max_velocity: Motor speed limit [rad/s]; None takes
            ``desc.motors.max_velocity``.
    """

    name = "motor_rate"

    def __init__(self, max_velocity: float | None = None) -> None:
        self.max_velocity = (None if max_velocity is None else
                             _positive(max_velocity, self.name, "max_velocity", "rad/s"))

    def rows(self, ctx: QpContext) -> LimitRows:
        """One row per motor, bounds +-max_velocity dt."""
        v = ctx.kin.desc.motors.max_velocity if self.max_velocity is None else self.max_velocity
        m = ctx.kin.motor_matrix
        b = ca.DM.ones(m.shape[0]) * (v * ctx.dt)
        return LimitRows(m, -b, b)


class TendonTensionLimit(Limit):
    """Tendon tension: min_tension <= T0 + G (q_cmd + dq) <= max_tension.

    The load-free tension model of elastic tendons
    (:func:`estimation.kinematics.tension_map`): no command may ask a motor
    for more than its stall tension, or let a tendon go slack (which breaks
    the actuation map). Bounds come from ``desc.tendons``.

    Args:
        recovery: Rate at which a command outside the bounds is brought
            back [N/s].
    """

    name = "tendon_tension"

    def __init__(self, recovery: float = 50.0) -> None:
        self.recovery = _positive(recovery, self.name, "recovery", "N/s")

    def rows(self, ctx: QpContext) -> LimitRows:
        """One row per tendon: the tension map G."""
        kin = ctx.kin
        tp = kin.desc.tendons
        g = kin.tension_matrix
        t = ca.DM(kin.tension_offset) + ca.DM(g) @ ctx.q_cmd
        hi = min(tp.max_tension, 1e9)
        lo, up = _recovering(tp.min_tension - t, hi - t, self.recovery * ctx.dt)
        return LimitRows(g, lo, up)


def default_tasks(attitude: bool = False) -> list[Task]:
    """Tip position (and optionally roll/pitch) tracking plus a posture term.

    The posture term keeps the cost well conditioned in the Jacobian's null
    space (smallest to largest curvature about 5e-4), which is what lets the
    polished OSQP answer match an exact solve there.
    """
    tasks: list[Task] = [TipPositionTask()]
    if attitude:
        tasks.append(TipAttitudeTask())
    tasks.append(PostureTask())
    return tasks


def default_limits() -> list[Limit]:
    """Bend cone, configuration rate, motor stroke and motor rate (DESIGN section 4)."""
    return [BendConeLimit(), ConfigRateLimit(), MotorStrokeLimit(), MotorRateLimit()]


def compile_c(fun: ca.Function) -> tuple[ca.Function, str]:
    """A C-compiled twin of an SX function, cached on disk by source hash.

    The CasADi VM runs the IK's prepare function (tip Jacobians, roll/pitch
    Jacobian, cost and bounds; about 3300 instructions) in about 30 us; the
    generated C (cc -O2) takes about a quarter of that. The shared object
    lives in ``$TDCR_CACHE_DIR`` (default ``~/.cache/tdcr``), so the
    compiler runs once per distinct problem.

    Args:
        fun: The function (SX, dense).

    Returns:
        (function, backend): the compiled function and ``"c"``, or ``fun``
        itself and ``"sx (<why>)"`` when no compiler or cache is usable.
    """
    f, backend = compile_native(fun)
    return f, backend.replace("vm", "sx", 1)


class _Bound:
    """A CasADi function evaluated in place on caller-owned arrays (no copies)."""

    def __init__(self, fun: ca.Function, args: Sequence[Array], res: Sequence[Array]) -> None:
        self._keep = (list(args), list(res))
        self._buf, self.eval = fun.buffer()
        for i, a in enumerate(args):
            if a.size != fun.nnz_in(i):
                raise SolverError(f"{fun.name()}: input {i} has {a.size} entries, "
                                  f"needs {fun.nnz_in(i)}")
            self._buf.set_arg(i, memoryview(a))  # type: ignore[call-arg,arg-type]
        for i, r in enumerate(res):
            self._buf.set_res(i, memoryview(r))  # type: ignore[call-arg,arg-type]


@dataclass(frozen=True)
class OsqpTuning:
    """OSQP settings and acceptance rules of :class:`IkSolver`.

    Tolerances are in the scaled problem (z = dq / s, unit box, rows
    normalised, cost normalised), so they read as fractions of one tick's
    reach. Polishing makes the answer exact on the active set that ADMM
    identified, which is what pins the null-space directions that the
    tolerances alone leave loose (NOTES.md). When polishing fails, or its
    answer breaks a limit, ADMM continues from where it stopped at
    ``retry_eps`` and polishes again.

    Attributes:
        eps_abs: Absolute tolerance [-].
        eps_rel: Relative tolerance [-].
        polishing: Run OSQP's active-set polishing.
        polish_refine_iter: Iterative refinement steps of the polish [-].
        delta: Polish regularisation [-].
        max_iter: ADMM iteration cap [-].
        check_termination: Check convergence every this many iterations [-];
            1 because a warm-started tick usually converges in one.
        scaling: OSQP's own Ruiz equilibration iterations [-]; 0 because the
            problem is scaled here, and re-equilibrating on every P update
            costs about 13 us.
        adaptive_rho: Let OSQP adapt rho (without it ADMM stalls here).
        polish_dual_tolerance: Accepted dual residual of a polished answer
            [-]. The polish's KKT solve leaves a roundoff dual residual that
            grows with the cost's conditioning: about 3e-9 with the loop's
            weights (position 1000, posture 0.1, damping 1e-4), where a bound
            of 1e-9 sent 60 % of ticks to a retry that ended at the same
            residual and moved dq by at most 1.3e-10 rad (8000 recorded
            ticks of track_circle). Primal residual, complementarity and
            the limit check keep ``tolerance``.
        retry_eps: Tolerance of the retry [-].
        retry_max_iter: Iteration cap of the retry [-].
        margin: Limits are shrunk by this for the solver [-, scaled units].
        tolerance: Accepted violation of the unshrunk limits, and accepted
            complementarity error of a polished answer [-, scaled units].
        inaccurate_bound: ``solved_inaccurate`` is accepted when both residuals
            are below this [-].
        scale_back: An answer that still breaks a limit after the retry
            (degenerate active sets can need ~1000 ADMM iterations) is
            scaled toward dq = 0 until it does not, and accepted as
            ``scaled_back`` if the factor is at least this; 1 disables it
            (such ticks then hold) [-].
    """

    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    polishing: bool = True
    polish_refine_iter: int = 3
    delta: float = 1e-9
    max_iter: int = 4000
    check_termination: int = 1
    scaling: int = 0
    adaptive_rho: bool = True
    polish_dual_tolerance: float = 1e-7
    retry_eps: float = 1e-7
    retry_max_iter: int = 500
    margin: float = 1e-6
    tolerance: float = 1e-9
    inaccurate_bound: float = 1e-4
    scale_back: float = 0.5


class IkSolver:
    """The per-tick QP differential IK.

    OSQP sees z = dq / s plus one auxiliary variable t with cost t^2 / 2 and
    the row t = 0. That row keeps the active set non-empty, so polishing
    always runs (exact answers when no limit is active, too) and OSQP 1.1
    never prints its unguarded "Polishing not needed" line (osqp/osqp#785).

    Args:
        kin: Kinematics of the robot.
        tasks: Cost terms (at least one).
        limits: Constraint sets.
        dt: Control period [s].
        tuning: OSQP settings and acceptance rules.
        history: Ticks of per-solve status and timing kept for :meth:`summary` [-].
        codegen: Compile the per-tick function to C (:func:`compile_c`);
            False keeps the CasADi VM (slower, no compiler needed).
        jacobian_at: ``estimate`` (DESIGN 4: J(q_hat)) or ``command`` (J(q_cmd), with
            the task error still taken on the estimate).

    Attributes:
        backend: ``"c"`` or ``"sx (...)"``: how the per-tick function runs.
        scale: Variable scale s (n,) [rad].
        m: Number of constraint rows after merging [-].
        row_owner: The limit(s) behind each row.
        solves, failures, polish_failures, retries: Counters [-].
        status_counts: Solves per status name.

    Raises:
        ConfigError: For an empty task list, a bad dt or history, or a
            limit row that is zero or of the wrong width.
    """

    def __init__(
        self,
        kin: Kinematics,
        tasks: Sequence[Task],
        limits: Sequence[Limit],
        dt: float,
        tuning: OsqpTuning | None = None,
        history: int = 1 << 18,
        codegen: bool = True,
        jacobian_at: str = "estimate",
    ) -> None:
        if jacobian_at not in JACOBIAN_AT:
            raise ConfigError("IkSolver", "jacobian_at", jacobian_at, " | ".join(JACOBIAN_AT))
        self.jacobian_at = jacobian_at
        if not tasks:
            raise ConfigError("IkSolver", "tasks", [], "at least one task")
        if history < 1:
            raise ConfigError("IkSolver", "history", history, ">= 1 [ticks]")
        self.kin = kin
        self.dt = _positive(dt, "IkSolver", "dt", "s")
        self.tasks = tuple(tasks)
        self.limits = tuple(limits)
        self.tuning = tuning or OsqpTuning()
        n = kin.n_q
        self.n = n
        self._need_position = any(isinstance(t, TipPositionTask) for t in self.tasks)
        self._need_attitude = any(isinstance(t, TipAttitudeTask) for t in self.tasks)
        rate = [lim for lim in self.limits if isinstance(lim, ConfigRateLimit)]
        # Variable scale: one tick's reach, so |z| <= 1 is the rate box.
        self.scale = rate[0].step_bound(n, self.dt).copy() if rate else np.full(n, 1e-3)

        self._build(kin, codegen)
        self._setup_osqp()

        self.history = int(history)
        # full() writes every page now: the ring's memory is taken up front, not
        # grown into over the first history ticks of a long run
        self._status = np.full(self.history, 0, np.int16)
        self._solve_t = np.full(self.history, 0.0)
        self._step_t = np.full(self.history, 0.0)
        self._iters = np.full(self.history, 0, np.int32)
        self.solves = 0
        self.failures = 0
        self.polish_failures = 0
        self.retries = 0
        self.status_counts: dict[str, int] = {}
        self._last_q_cmd: Array | None = None
        self._zero_n = np.zeros(n)
        self._zero_x = np.zeros(n + 1)
        self._zero_y = np.zeros(self.m + 1)

    # ------------------------------------------------------------------ build
    def _build(self, kin: Kinematics, codegen: bool) -> None:
        n = self.n
        q_hat = ca.SX.sym("q_hat", n)
        q_cmd = ca.SX.sym("q_cmd", n)
        meas = ca.SX.sym("meas", 7)  # measured tip position (3) and quaternion w, x, y, z
        use_meas = ca.SX.sym("use_meas")
        ref = ca.SX.sym("ref", 10)  # position 3, velocity 3, roll/pitch 2, rate 2

        p_fk = kin.f_tip(q_hat)[0]
        # The task error is always on the estimate; its Jacobian may be taken at
        # the (noise-free) command instead, so estimator noise near a singular
        # pose cannot swing the direction of motion.
        q_j = q_cmd if self.jacobian_at == "command" else q_hat
        jp = kin.f_jac_tip(q_j)[0]
        rp_fk = kin.f_rp(q_hat)[0]
        jrp = kin.f_rp(q_j)[1]
        quat = meas[3:7] / ca.norm_2(meas[3:7])
        w, x, y, z = quat[0], quat[1], quat[2], quat[3]
        # Same convention as f_rp: roll = atan2(R21, R22), pitch = asin(-R20).
        rp_meas = ca.vertcat(
            ca.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
            ca.asin(ca.fmin(ca.fmax(-2 * (x * z - w * y), -1.0), 1.0)),
        )
        ctx = QpContext(
            kin=kin, dt=self.dt, n=n, q_hat=q_hat, q_cmd=q_cmd,
            tip_position=ca.if_else(use_meas > 0.5, meas[0:3], p_fk),
            tip_roll_pitch=ca.if_else(use_meas > 0.5, rp_meas, rp_fk),
            jac_position=jp, jac_roll_pitch=jrp,
            ref_position=ref[0:3], ref_velocity=ref[3:6],
            ref_roll_pitch=ref[6:8], ref_roll_pitch_rate=ref[8:10],
        )
        self.context = ctx
        inputs = [q_hat, q_cmd, meas, use_meas, ref]

        # Cost, in z = dq / s, normalised by its largest diagonal entry.
        s = ca.DM(self.scale)
        smat = ca.diag(s)
        p_sum = ca.SX.zeros(n, n)
        q_sum = ca.SX.zeros(n)
        residuals = []
        for t in self.tasks:
            residuals.append(t.residual(ctx))
            p_t, q_t = t.cost(ctx)
            p_sum += p_t
            q_sum += q_t
        p_z = smat @ p_sum @ smat
        c = ca.fmax(ca.mmax(ca.diag(p_z)), 1e-300)
        p_z = p_z / c
        q_z = (s * q_sum) / c
        iu, ju = np.triu_indices(n)
        order = np.lexsort((iu, ju))  # CSC: column by column, rows ascending
        self._p_rows = iu[order]
        self._p_cols = ju[order]
        # The auxiliary variable (index n) has cost t^2 / 2 and the row t = 0.
        px = ca.vertcat(*[p_z[int(i), int(j)] for i, j in zip(self._p_rows, self._p_cols,
                                                               strict=True)], 1.0)

        # Constraint rows, normalised in z-space with the first nonzero entry
        # positive; rows that coincide (a box row and a cone facet pair, motor
        # stroke and motor rate) are merged by intersecting their bounds.
        merged: dict[tuple[float, ...], int] = {}
        a_rows: list[Array] = []
        lows: list[Expr] = []
        ups: list[Expr] = []
        self.row_owner: list[str] = []
        for lim in self.limits:
            lr = lim.rows(ctx)
            mat = np.asarray(lr.matrix, float)
            if mat.ndim != 2 or mat.shape[1] != n:
                raise ConfigError(lim.name, "matrix", mat.shape, f"(rows, {n})")
            for k in range(mat.shape[0]):
                row = mat[k] * self.scale
                norm = float(np.linalg.norm(row))
                if not norm > 0.0:
                    raise ConfigError(lim.name, f"row {k}", mat[k].tolist(), "a nonzero row")
                lo, up = lr.lower[k] / norm, lr.upper[k] / norm
                row = row / norm
                if row[np.flatnonzero(np.abs(row) > 1e-12)[0]] < 0:
                    row, lo, up = -row, -up, -lo
                key = tuple(np.round(row, 12).tolist())
                if key in merged:
                    j = merged[key]
                    lows[j] = ca.fmax(lows[j], lo)
                    ups[j] = ca.fmin(ups[j], up)
                    if lim.name not in self.row_owner[j].split("+"):
                        self.row_owner[j] += "+" + lim.name
                else:
                    merged[key] = len(a_rows)
                    a_rows.append(row)
                    lows.append(lo)
                    ups.append(up)
                    self.row_owner.append(lim.name)
        m = self.m = len(a_rows)
        self.a_scaled = np.array(a_rows).reshape(m, n)
        big = osqp.constant("OSQP_INFTY")
        lo_v = ca.fmax(ca.vertcat(*lows), -big) if m else ca.SX.zeros(0)
        up_v = ca.fmin(ca.vertcat(*ups), big) if m else ca.SX.zeros(0)
        mid = 0.5 * (ca.fmax(lo_v, -1e3) + ca.fmin(up_v, 1e3))
        marg = self.tuning.margin
        lo_s = ca.vertcat(ca.fmin(lo_v + marg, mid), 0.0)
        up_s = ca.vertcat(ca.fmax(up_v - marg, mid), 0.0)
        gap = ca.mmin(ca.vertcat(up_v - lo_v, 1.0))

        # One output vector whose last entry is finite only if everything the QP
        # uses is: the inputs enter too, since fmin/fmax clipping drops NaN.
        used = ca.sum1(q_hat) + ca.sum1(q_cmd) + ca.if_else(use_meas > 0.5, ca.sum1(meas), 0.0)
        if self._need_position:
            used += ca.sum1(ref[0:6])
        if self._need_attitude:
            used += ca.sum1(ref[6:10])
        body = ca.vertcat(px, q_z, 0.0, lo_s, up_s, lo_v, up_v, gap)
        data = ca.vertcat(body, ca.sum1(body) + 1e-300 * used)
        self._f_prepare = ca.Function("tdcr_ik_prepare", inputs, [data])
        fun, self.backend = compile_c(self._f_prepare) if codegen else (
            self._f_prepare, "sx (codegen off)")
        self._prep = FastFunction(fun)
        self._prep.args[2][3] = 1.0  # identity quaternion while no pose is measured
        cuts = np.cumsum([0, px.numel(), n + 1, m + 1, m + 1, m, m, 1, 1])
        buf = self._prep.res[0]
        self._px, self._qz, self._ls, self._us, self._lo, self._up = (
            buf[cuts[i] : cuts[i + 1]] for i in range(6)
        )
        self._data = buf
        self._gap_index = int(cuts[6])
        self._flag_index = int(cuts[7])

        # Acceptance check and the step back in dq units, evaluated in place
        # on the solution copy, the prepare output and the q_cmd input.
        zs = ca.SX.sym("z", n + 1)
        ys = ca.SX.sym("y", m + 1)
        dat = ca.SX.sym("data", buf.size)
        qc = ca.SX.sym("q_cmd", n)
        az = ca.DM(self.a_scaled) @ zs[:n] if m else ca.SX.zeros(0)
        lo_in, up_in = dat[cuts[4] : cuts[5]], dat[cuts[5] : cuts[6]]
        viol = ca.mmax(ca.vertcat(az - up_in, lo_in - az, -1.0))
        # Complementarity on the solver's rows: OSQP's y_i > 0 means the upper
        # bound is active and y_i < 0 the lower one. A polish that kept a row
        # active on the wrong side (osqp/osqp#790) shows up as y_i times the
        # row's whole interval.
        y = ys[:m]
        ls_in, us_in = dat[cuts[2] : cuts[2] + m], dat[cuts[3] : cuts[3] + m]
        compl = ca.mmax(ca.vertcat(ca.fmax(y, 0) * (us_in - az), ca.fmax(-y, 0) * (az - ls_in),
                                   0.0))
        # Largest t in [0, 1] with t z inside the unshrunk limits: z = 0 is
        # feasible whenever q_cmd is (l <= 0 <= u), so a slightly infeasible
        # answer can be pulled back along the ray to 0.
        r_up = ca.if_else(az > up_in, up_in / ca.fmax(az, 1e-300), 1.0)
        r_lo = ca.if_else(az < lo_in, lo_in / ca.fmin(az, -1e-300), 1.0)
        t_back = ca.fmin(ca.mmin(ca.vertcat(r_up, r_lo, 1.0)), 1.0)
        dq = s * zs[:n]
        self._f_finish = ca.Function("tdcr_ik_finish", [zs, ys, dat, qc],
                                     [ca.vertcat(dq, qc + dq, t_back, viol, compl)])
        self._z = np.zeros(n + 1)
        self._y = np.zeros(m + 1)
        self._fin_out = np.zeros(2 * n + 3)
        # Compiled too: in CasADi's VM this check (36 rows) cost ~13 us a call.
        fin_fun = compile_c(self._f_finish)[0] if codegen else self._f_finish
        self._fin = _Bound(fin_fun, [self._z, self._y, buf, self._prep.args[1]],
                           [self._fin_out])

        self._task_rows = [int(r.error.numel()) for r in residuals]
        self._f_terms = ca.Function(
            "tdcr_ik_terms", inputs,
            [ca.vertcat(*[ca.vec(r.jacobian) for r in residuals], *[r.error for r in residuals])],
        )

    def _setup_osqp(self) -> None:
        n, m = self.n, self.m  # OSQP sees n + 1 variables and m + 1 rows
        # Representative values: the straight pose, holding still.
        a = self._prep.args
        a[0][:] = 0.0
        a[1][:] = 0.0
        a[3][0] = 0.0
        a[4][:] = 0.0
        a[4][0:3] = self.kin.tip(np.zeros(n))[0]
        self._prep()
        if not np.all(np.isfinite(self._data)):
            raise SolverError("IkSolver: the QP data at the straight pose are not finite")
        rows = np.append(self._p_rows, n)
        counts = np.bincount(np.append(self._p_cols, n), minlength=n + 1)
        p_csc = sp.csc_matrix(
            (self._px.copy(), rows.astype(np.int64),
             np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)),
            shape=(n + 1, n + 1),
        )
        a_full = np.zeros((m + 1, n + 1))
        a_full[:m, :n] = self.a_scaled
        a_full[m, n] = 1.0
        t = self.tuning
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            p_csc, self._qz.copy(), sp.csc_matrix(a_full), self._ls.copy(), self._us.copy(),
            eps_abs=t.eps_abs, eps_rel=t.eps_rel, polishing=int(t.polishing),
            polish_refine_iter=t.polish_refine_iter, delta=t.delta, max_iter=t.max_iter,
            check_termination=t.check_termination, scaling=t.scaling,
            adaptive_rho=int(t.adaptive_rho), verbose=False, warm_starting=True,
        )
        # The bound C solver, skipping the Python wrapper's per-call copies and
        # its info namespace (osqp 1.x): several microseconds per tick.
        self._solver = self._osqp._solver
        # get_settings() is a view of the live settings, so keep separate copies.
        self._settings = self._copy_settings()
        self._retry_settings = self._copy_settings(
            eps_abs=t.retry_eps, eps_rel=t.retry_eps, max_iter=t.retry_max_iter)

    def _copy_settings(self, **changes: float) -> object:
        ext = self._osqp.ext
        live = self._solver.get_settings()
        out = ext.OSQPSettings()
        ext.osqp_set_default_settings(out)
        for key in dir(live):
            if not key.startswith("_"):
                setattr(out, key, getattr(live, key))
        for key, value in changes.items():
            setattr(out, key, value)
        return out

    # ------------------------------------------------------------------- tick
    def _load(self, q_hat: Array, x_hat: Pose | None, reference: IkReference,
              q_cmd: Array) -> None:
        a = self._prep.args
        a[0][:] = q_hat
        a[1][:] = q_cmd
        if x_hat is None:
            a[3][0] = 0.0
        else:
            a[2][0:3] = x_hat.position
            a[2][3:7] = x_hat.quat
            a[3][0] = 1.0
        r = a[4]
        if self._need_position:
            if reference.position is None:
                raise SolverError("IkSolver.step: a tip_position task needs reference.position")
            r[0:3] = reference.position
            r[3:6] = 0.0 if reference.velocity is None else reference.velocity
        if self._need_attitude:
            if reference.roll_pitch is None:
                raise SolverError("IkSolver.step: a tip_attitude task needs reference.roll_pitch")
            r[6:8] = reference.roll_pitch
            r[8:10] = 0.0 if reference.roll_pitch_rate is None else reference.roll_pitch_rate

    def _check(self) -> tuple[float, float]:
        # Limit violation (unshrunk) and complementarity of the current solution.
        sol = self._solver.solution
        self._z[:] = sol.x
        self._y[:] = sol.y
        self._fin.eval()
        return float(self._fin_out[-2]), float(self._fin_out[-1])

    def _solve_once(self) -> None:
        self._solver.solve()
        if int(self._solver.info.status_val) == _SIGINT:
            # OSQP listens for SIGINT during a solve and swallows it (status
            # "interrupted"): hand the Ctrl-C back to Python's handler, so the
            # run stops with a partial report instead of counting a QP failure.
            signal.raise_signal(signal.SIGINT)

    def _solve(self) -> tuple[int, int, bool]:
        s = self._solver
        tol = self.tuning.tolerance
        dual_tol = self.tuning.polish_dual_tolerance
        self._solve_once()
        info = s.info
        code = int(info.status_val)
        iters = int(info.iter)
        viol, compl = self._check() if code == _SOLVED else (0.0, 0.0)
        # An exact polish has zero residuals and complementarity (the dual one
        # to the KKT solve's roundoff); OSQP also reports success for a polish
        # that merely lowered the residuals.
        polished = (info.status_polish == 1 and info.dual_res <= dual_tol
                    and info.prim_res <= tol and compl <= tol)
        if self.tuning.polishing and code == _SOLVED and not (polished and viol <= tol):
            # Polishing missed the active set: tighten and go on from here.
            self.retries += 1
            s.update_settings(self._retry_settings)
            try:
                self._solve_once()
            finally:
                s.update_settings(self._settings)
            info = s.info
            code = int(info.status_val)
            iters += int(info.iter)
            viol, compl = self._check() if code == _SOLVED else (0.0, 0.0)
            polished = (info.status_polish == 1 and info.dual_res <= dual_tol
                        and info.prim_res <= tol and compl <= tol)
        if code == _SOLVED_INACCURATE:
            bound = self.tuning.inaccurate_bound
            if info.prim_res <= bound and info.dual_res <= bound:
                code = _SOLVED
                viol, compl = self._check()
            else:
                code = STATUS_INACCURATE
        if code == _SOLVED and not viol <= tol:
            t_back = float(self._fin_out[-3])
            if self.tuning.scale_back >= 1.0 or not t_back >= self.tuning.scale_back:
                code = STATUS_LIMIT_VIOLATION
            else:
                code = STATUS_SCALED_BACK
        return code, iters, polished

    def step(
        self, q_hat: Array, x_hat: Pose | None, reference: IkReference, q_cmd: Array
    ) -> IkResult:
        """One IK tick.

        Args:
            q_hat: Estimated configuration (n,) [rad]; the Jacobians are taken here.
            x_hat: Measured tip pose, or None to use FK(q_hat).
            reference: Targets of the tasks at this tick.
            q_cmd: Current command (n,) [rad]; the limits apply to q_cmd + dq.

        Returns:
            The step; on failure dq = 0 and q_cmd is held (or the last good
            command if the given one is not finite), with ``ok`` False.

        Raises:
            SolverError: If a configured task has no reference, or q_cmd is not
                finite and no previous command is held.
        """
        t0 = time.perf_counter()
        self._load(q_hat, x_hat, reference, q_cmd)
        self._prep()
        solve_time = 0.0
        iters = 0
        polished = False
        data = self._data
        if not math.isfinite(data[self._flag_index]):
            code = STATUS_NONFINITE
        elif data[self._gap_index] < 0.0:
            code = STATUS_EMPTY_BOUNDS
        elif (self._solver.update_data_vec(self._qz, self._ls, self._us)
              or self._solver.update_data_mat(self._px, None, None, None)):
            code = STATUS_UPDATE_ERROR
        else:
            ts = time.perf_counter()
            code, iters, polished = self._solve()
            solve_time = time.perf_counter() - ts
        ok = code == _SOLVED or code == STATUS_SCALED_BACK
        if ok:
            out = self._fin_out.copy()
            dq = out[: self.n]
            q_new = out[self.n : 2 * self.n]
            if code == STATUS_SCALED_BACK:
                dq *= out[-3]
                q_new = np.asarray(q_cmd, float) + dq
            self._last_q_cmd = q_new
            if self.tuning.polishing and not polished:
                self.polish_failures += 1
        else:
            q_new = self._held(q_cmd)
            dq = self._zero_n.copy()
            if code not in (STATUS_NONFINITE, STATUS_EMPTY_BOUNDS):
                # The iterates of a failed solve are no use as a warm start.
                self._solver.warm_start(self._zero_x, self._zero_y)
        step_time = time.perf_counter() - t0
        k = self.solves % self.history
        self._status[k] = code
        self._solve_t[k] = solve_time
        self._step_t[k] = step_time
        self._iters[k] = iters
        self.solves += 1
        name = STATUS_NAMES.get(code, f"status_{code}")
        self.status_counts[name] = self.status_counts.get(name, 0) + 1
        return IkResult(dq, q_new, name, solve_time, step_time, ok, iters, polished, code)

    def _held(self, q_cmd: Array) -> Array:
        self.failures += 1
        q_arr = np.array(q_cmd, dtype=float)
        if q_arr.shape == (self.n,) and np.all(np.isfinite(q_arr)):
            return q_arr
        if self._last_q_cmd is not None:
            return self._last_q_cmd.copy()
        raise SolverError(
            f"IkSolver.step: q_cmd {q_arr.tolist()} is not finite and no previous command "
            "is held")

    # ------------------------------------------------------------- inspection
    def summary(self) -> dict[str, Any]:
        """Solve statistics over the kept history (counts over every solve).

        Returns:
            ``solves``, ``failures``, ``polish_failures``, ``polish_retries``,
            ``status_counts``, ``backend``, median / p99 / max of ``solve_us``
            and ``step_us`` [us], and the median and max ADMM ``iterations``.
        """
        k = min(self.solves, self.history)
        out: dict[str, Any] = {
            "solves": self.solves,
            "failures": self.failures,
            "polish_failures": self.polish_failures,
            "polish_retries": self.retries,
            "status_counts": dict(self.status_counts),
            "backend": self.backend,
        }
        if k:
            for key, arr in (("solve_us", self._solve_t[:k]), ("step_us", self._step_t[:k])):
                out[key] = {
                    "median": float(np.median(arr) * 1e6),
                    "p99": float(np.percentile(arr, 99) * 1e6),
                    "max": float(arr.max() * 1e6),
                }
            out["iterations"] = {"median": float(np.median(self._iters[:k])),
                                 "max": int(self._iters[:k].max())}
        return out

    def recent(self) -> tuple[NDArray[np.int16], Array, Array]:
        """Status codes, solve times [s] and step times [s] kept, oldest first.

        Codes map to names through :data:`STATUS_NAMES`.
        """
        k = min(self.solves, self.history)
        start = self.solves % self.history if self.solves > self.history else 0
        idx = (np.arange(k) + start) % self.history
        return self._status[idx].copy(), self._solve_t[idx].copy(), self._step_t[idx].copy()

    def task_terms(
        self, q_hat: Array, x_hat: Pose | None, reference: IkReference, q_cmd: Array
    ) -> dict[str, tuple[Array, Array]]:
        """Each task's (J, e) at these inputs, by task name (allocates; for tests and tools)."""
        self._load(q_hat, x_hat, reference, q_cmd)
        out = np.asarray(self._f_terms(*self._prep.args)).ravel()
        jac: list[Array] = []
        pos = 0
        for r in self._task_rows:
            jac.append(out[pos : pos + r * self.n].reshape((r, self.n), order="F"))
            pos += r * self.n
        res = {}
        for t, r, j in zip(self.tasks, self._task_rows, jac, strict=True):
            res[t.name] = (j, out[pos : pos + r].copy())
            pos += r
        return res

    def problem(
        self, q_hat: Array, x_hat: Pose | None, reference: IkReference, q_cmd: Array
    ) -> tuple[Array, Array, Array, Array, Array]:
        """The QP of one tick in dq units, dense (allocates; for tests and tools).

        Returns:
            (P, q, A, l, u): the objective 1/2 dq^T P dq + q^T dq, up to a
            positive factor, and l <= A dq <= u, the unshrunk limits.
        """
        self._load(q_hat, x_hat, reference, q_cmd)
        self._prep()
        pz = np.zeros((self.n, self.n))
        pz[self._p_rows, self._p_cols] = self._px[:-1]
        pz = pz + np.triu(pz, 1).T
        sinv = 1.0 / self.scale
        p = sinv[:, None] * pz * sinv[None, :]
        q = self._qz[: self.n] * sinv
        a = self.a_scaled * sinv[None, :]
        return p, q, a, self._lo.copy(), self._up.copy()
