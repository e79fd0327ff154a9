"""The QP differential IK: Jacobians, exactness against an independent solve,
limits under random references, failure handling, closed-loop convergence."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from controller.ik import (
    BendConeLimit,
    ConfigRateLimit,
    DampingTask,
    IkReference,
    IkSolver,
    Limit,
    LimitRows,
    MotorRateLimit,
    MotorStrokeLimit,
    PostureTask,
    QpContext,
    TendonTensionLimit,
    TipAttitudeTask,
    TipPositionTask,
    default_limits,
    default_tasks,
)
from estimation.kinematics import Kinematics
from hardware.description import load_description
from hardware.errors import ConfigError, SolverError
from hardware.messages import Pose

DT = 1e-3
Q_DOT = 2.0  # ConfigRateLimit default [rad/s]
FACETS = 16  # BendConeLimit default


@pytest.fixture(scope="module")
def kin() -> Kinematics:
    return Kinematics(load_description())


def _rp(kin: Kinematics, q: np.ndarray) -> np.ndarray:
    return np.asarray(kin.f_rp(q)[0]).ravel()


def _random_q(rng: np.random.Generator, kin: Kinematics, frac: float = 0.8) -> np.ndarray:
    q = []
    for sec in kin.desc.sections:
        r = frac * sec.max_bend * math.cos(math.pi / FACETS) * math.sqrt(rng.uniform())
        a = rng.uniform(-math.pi, math.pi)
        q += [r * math.cos(a), r * math.sin(a)]
    return np.array(q)


# --------------------------------------------------------------------------- exact reference
def active_set_qp(p: np.ndarray, q: np.ndarray, a: np.ndarray, lo: np.ndarray, up: np.ndarray,
                  max_iter: int = 500) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Exact min 1/2 x'Px + q'x s.t. lo <= Ax <= up (P > 0), primal active set from x = 0.

    Returns x, the multipliers of the one-sided rows G x <= h, and the working set.
    """
    g_rows, h = [], []
    for i in range(a.shape[0]):
        if np.isfinite(up[i]):
            g_rows.append(a[i])
            h.append(up[i])
        if np.isfinite(lo[i]):
            g_rows.append(-a[i])
            h.append(-lo[i])
    g = np.array(g_rows)
    hv = np.array(h)
    n = p.shape[0]
    x = np.zeros(n)
    assert np.all(g @ x <= hv + 1e-15), "x = 0 must be feasible"
    work: list[int] = []
    for _ in range(max_iter):
        grad = p @ x + q
        k = len(work)
        gw = g[work] if k else np.zeros((0, n))
        kkt = np.block([[p, gw.T], [gw, np.zeros((k, k))]])
        step = np.linalg.lstsq(kkt, np.concatenate([-grad, np.zeros(k)]), rcond=None)[0][:n]
        gp = g @ step
        alpha, block = 1.0, None
        for i in range(len(hv)):
            if i in work or gp[i] <= 0:
                continue
            t = (hv[i] - g[i] @ x) / gp[i]
            if t < alpha:
                alpha, block = max(t, 0.0), i
        x = x + alpha * step
        if block is not None:
            work.append(block)
            continue
        lam = np.zeros(len(hv))
        if not work:
            return x, lam, work
        lw = np.linalg.lstsq(g[work].T, -(p @ x + q), rcond=None)[0]
        if lw.min() >= -1e-12 * max(1.0, np.abs(lw).max()):
            lam[work] = lw
            return x, lam, work
        work.pop(int(np.argmin(lw)))
    raise AssertionError("active set did not converge")


def certify(p, q, a, lo, up, x, lam) -> None:
    """KKT certificate of optimality of x (so the reference itself is trusted)."""
    g_rows, h = [], []
    for i in range(a.shape[0]):
        if np.isfinite(up[i]):
            g_rows.append(a[i])
            h.append(up[i])
        if np.isfinite(lo[i]):
            g_rows.append(-a[i])
            h.append(-lo[i])
    g = np.array(g_rows)
    hv = np.array(h)
    scale = np.abs(p).max() * max(np.abs(x).max(), 1e-12) + np.abs(q).max()
    assert np.all(g @ x <= hv + 1e-12)  # primal
    assert np.all(lam >= 0)  # dual
    assert np.abs(lam * (g @ x - hv)).max() <= 1e-10 * scale  # complementarity
    assert np.abs(p @ x + q + g.T @ lam).max() <= 1e-9 * scale  # stationarity


def polygon_rows(kin: Kinematics, q_cmd: np.ndarray, facets: int = FACETS):
    rows, ups = [], []
    beta = 2 * np.pi * np.arange(facets) / facets
    normals = np.stack([np.cos(beta), np.sin(beta)], axis=1)
    for i, sec in enumerate(kin.desc.sections):
        for nrm in normals:
            r = np.zeros(kin.n_q)
            r[2 * i : 2 * i + 2] = nrm
            rows.append(r)
            ups.append(sec.max_bend * math.cos(math.pi / facets) - nrm @ q_cmd[2 * i : 2 * i + 2])
    return np.array(rows), np.array(ups)


def first_principles_qp(kin, q_hat, q_cmd, ref: IkReference, stroke=None, attitude=True):
    """The DESIGN section 4 QP written out in numpy, independent of controller.ik."""
    desc = kin.desc
    n = kin.n_q
    pos_task, att_task, post_task = TipPositionTask(), TipAttitudeTask(), PostureTask()
    jp, _ = kin.jacobians(q_hat)
    rp, jrp = kin.f_rp(q_hat)
    rp = np.asarray(rp).ravel()
    jrp = np.asarray(jrp)
    p_hat = kin.tip(q_hat)[0]
    assert ref.position is not None and ref.velocity is not None
    assert ref.roll_pitch is not None
    e_p = DT * ref.velocity + min(pos_task.gain * DT, 1) * (ref.position - p_hat)
    d = ref.roll_pitch - rp
    d = np.arctan2(np.sin(d), np.cos(d))
    e_a = DT * np.zeros(2) + min(att_task.gain * DT, 1) * d
    e_q = min(post_task.gain * DT, 1) * (0 - q_cmd)
    terms = [(jp, e_p, pos_task.weight)]
    if attitude:
        terms.append((jrp, e_a, att_task.weight))
    terms.append((np.eye(n), e_q, np.full(n, 10.0)))
    hess = sum(2 * j.T @ np.diag(w**2) @ j for j, _, w in terms)
    lin = sum(-2 * j.T @ np.diag(w**2) @ e for j, e, w in terms)
    cone, cone_up = polygon_rows(kin, q_cmd)
    m = kin.motor_matrix
    s = desc.motors.stroke if stroke is None else stroke
    alpha = m @ q_cmd
    vdt = desc.motors.max_velocity * DT
    a = np.vstack([cone, np.eye(n), m])
    lo = np.concatenate([np.full(len(cone_up), -np.inf), np.full(n, -Q_DOT * DT),
                         np.maximum(-s - alpha, -vdt)])
    up = np.concatenate([cone_up, np.full(n, Q_DOT * DT), np.minimum(s - alpha, vdt)])
    return hess, lin, a, lo, up


def _circle(t: float, centre: np.ndarray, radius: float, f: float = 0.5):
    w = 2 * np.pi * f
    pos = centre + radius * np.array([np.cos(w * t) - 1, np.sin(w * t), 0.0])
    vel = radius * w * np.array([-np.sin(w * t), np.cos(w * t), 0.0])
    return pos, vel


# --------------------------------------------------------------------------- Jacobians
def test_task_jacobians_match_finite_differences(kin):
    ik = IkSolver(kin, default_tasks(attitude=True), default_limits(), DT, codegen=False)
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(5):
        q = _random_q(rng, kin)
        ref = IkReference(np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(2))
        terms = ik.task_terms(q, None, ref, q)
        jp, jrp = terms["tip_position"][0], terms["tip_attitude"][0]
        fd_p = np.zeros((3, 6))
        fd_rp = np.zeros((2, 6))
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h
            fd_p[:, k] = (kin.tip(q + dq)[0] - kin.tip(q - dq)[0]) / (2 * h)
            fd_rp[:, k] = (_rp(kin, q + dq) - _rp(kin, q - dq)) / (2 * h)
        np.testing.assert_allclose(jp, fd_p, atol=1e-7)
        np.testing.assert_allclose(jrp, fd_rp, atol=1e-6)
        np.testing.assert_allclose(np.asarray(kin.f_rp(q)[1]), fd_rp, atol=1e-6)
        np.testing.assert_allclose(terms["posture"][0], np.eye(6))


def test_task_errors_close_the_loop_on_the_estimate(kin):
    ik = IkSolver(kin, default_tasks(attitude=True), default_limits(), DT, codegen=False)
    q = np.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.2])
    q_cmd = q + 0.05
    p, r = kin.tip(q)
    pos, vel = p + [0.01, -0.02, 0.005], np.array([0.1, 0.0, -0.2])
    rate = np.array([0.2, 0.1])
    ref = IkReference(pos, vel, _rp(kin, q) + [0.05, -0.03], rate)
    terms = ik.task_terms(q, None, ref, q_cmd)
    k = 50.0 * DT
    np.testing.assert_allclose(terms["tip_position"][1], DT * vel + k * (pos - p), atol=1e-12)
    np.testing.assert_allclose(terms["tip_attitude"][1],
                               DT * rate + k * np.array([0.05, -0.03]), atol=1e-12)
    np.testing.assert_allclose(terms["posture"][1], 1.0 * DT * (0 - q_cmd), atol=1e-12)
    # A measured pose equal to FK(q_hat) gives the same errors as no measurement.
    quat = Rotation.from_matrix(r).as_quat(scalar_first=True)
    measured = ik.task_terms(q, Pose(tuple(p), tuple(quat)), ref, q_cmd)
    for name in terms:
        np.testing.assert_allclose(measured[name][1], terms[name][1], atol=1e-12)
    # ...and a measured pose that differs shifts only the tracking errors.
    off = ik.task_terms(q, Pose(tuple(p + [0.002, 0, 0]), tuple(quat)), ref, q_cmd)
    np.testing.assert_allclose(off["tip_position"][1] - terms["tip_position"][1],
                               [-k * 0.002, 0, 0], atol=1e-12)


# --------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("attitude", [False, True])
def test_osqp_matches_an_exact_solve_including_the_null_space(kin, attitude):
    """dq from OSQP vs an independent exact active-set solve of the same QP."""
    ik = IkSolver(kin, default_tasks(attitude=attitude), default_limits(), DT, codegen=False)
    q = np.array([0.3, 0.1, -0.2, 0.4, 0.5, -0.3])
    centre = kin.tip(q)[0]
    rp_ref = np.array([0.2, 0.1])
    worst = 0.0
    constrained = 0
    for k in range(1500):
        # A 15 cm circle at 0.5 Hz: fast enough to saturate the rate limits.
        pos, vel = _circle(k * DT, centre, 0.15)
        ref = IkReference(pos, vel, rp_ref, None)
        res = ik.step(q, None, ref, q)
        if k % 15 == 0:
            hess, lin, a, lo, up = first_principles_qp(kin, q, q, ref, attitude=attitude)
            x, lam, work = active_set_qp(hess, lin, a, lo, up)
            certify(hess, lin, a, lo, up, x, lam)
            constrained += bool(work)
            if res.status == "solved":
                worst = max(worst, float(np.abs(res.dq - x).max()))
        q = res.q_cmd
    print(f"\nattitude={attitude}: max |dq - exact| = {worst:.2e} rad over "
          f"{1500 // 15} checks, {constrained} with active limits; {ik.summary()}")
    assert constrained >= 10  # the comparison covers active limits, not only free steps
    assert ik.status_counts["solved"] >= 1485  # inexact (scaled-back) or held ticks are rare
    # 1e-7 rad: the 1e-6 solver margin is 2e-9 rad; an unpolished ADMM answer
    # at eps 1e-3 is typically off by 1e-5..1e-3 rad in the null space.
    assert worst <= 1e-7


# --------------------------------------------------------------------------- limits
STROKE = 4.0  # tighter than the reference robot's 12 rad, so the stroke limit binds


@pytest.fixture(scope="module")
def tight(kin) -> IkSolver:
    limits = [BendConeLimit(), ConfigRateLimit(), MotorStrokeLimit(stroke=STROKE),
              MotorRateLimit()]
    return IkSolver(kin, default_tasks(attitude=True), limits, DT, codegen=False)


def _check_limits(kin, q_old: np.ndarray, q_new: np.ndarray) -> None:
    _, gap = polygon_rows(kin, q_new)
    dq = q_new - q_old
    assert np.all(gap >= -1e-12), "bend cone"
    assert np.all(np.abs(dq) <= Q_DOT * DT * (1 + 1e-9)), "q rate"
    m = kin.motor_matrix
    vmax = kin.desc.motors.max_velocity
    assert np.all(np.abs(m @ dq) <= vmax * DT * (1 + 1e-9)), "motor rate"
    assert np.all(np.abs(m @ q_new) <= STROKE + 1e-12), "motor stroke"


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2**32 - 1),
    radius_frac=st.floats(0.0, 0.9999),
    target=st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    speed=st.floats(0.0, 2.0),
    bias=st.floats(0.0, 0.3),
)
def test_no_command_ever_breaks_a_limit(kin, tight, seed, radius_frac, target, speed, bias):
    rng = np.random.default_rng(seed)
    q = []
    for sec in kin.desc.sections:
        r = radius_frac * sec.max_bend * math.cos(math.pi / FACETS)
        a = rng.uniform(-math.pi, math.pi)
        q += [r * math.cos(a), r * math.sin(a)]
    q_cmd = np.array(q)
    alpha = kin.motor_matrix @ q_cmd
    if np.abs(alpha).max() > STROKE:  # bring the start inside the stroke, same direction
        q_cmd *= 0.999 * STROKE / np.abs(alpha).max()
    offset = bias * rng.standard_normal(6)  # the estimate differs from the command (payload)
    vel = speed * rng.standard_normal(3)
    rp = rng.uniform(-1.5, 1.5, 2)
    for k in range(12):
        ref = IkReference(np.array(target) + vel * k * DT, vel, rp, rng.standard_normal(2))
        res = tight.step(q_cmd + offset, None, ref, q_cmd)
        _check_limits(kin, q_cmd, res.q_cmd)
        if not res.ok:
            np.testing.assert_array_equal(res.q_cmd, q_cmd)
        q_cmd = res.q_cmd


@pytest.mark.parametrize("target", [(0.45, 0.0, 0.0), (0.2, 0.2, 0.0)])
def test_limits_hold_at_the_workspace_boundary(kin, target):
    """Unreachable targets drive the command onto the cone and stroke limits."""
    limits = [BendConeLimit(), ConfigRateLimit(), MotorStrokeLimit(stroke=STROKE),
              MotorRateLimit()]
    ik = IkSolver(kin, default_tasks(), limits, DT, codegen=False)
    q_cmd = np.zeros(6)
    closest = np.inf
    for _ in range(1500):
        res = ik.step(q_cmd, None, IkReference(np.array(target), np.zeros(3)), q_cmd)
        _check_limits(kin, q_cmd, res.q_cmd)
        q_cmd = res.q_cmd
        _, gap = polygon_rows(kin, q_cmd)
        closest = min(closest, gap.min(), STROKE - np.abs(kin.motor_matrix @ q_cmd).max())
    assert closest < 1e-6  # it did reach a limit
    counts = ik.summary()["status_counts"]
    assert counts.get("solved", 0) >= 1490  # and kept moving: no stall on the boundary


def test_a_command_outside_the_cone_is_brought_back_at_the_recovery_rate(kin):
    recovery = 0.5  # BendConeLimit default [rad/s]
    ik = IkSolver(kin, default_tasks(), default_limits(), DT, codegen=False)
    theta_c = kin.desc.sections[0].max_bend * math.cos(math.pi / FACETS)
    q_cmd = np.array([1.02 * theta_c, 0.0, 0.0, 0.0, 0.0, 0.0])
    # Ask for even more bending: only the limit pulls the command back.
    target = kin.tip(np.array([1.3 * theta_c, 0, 0, 0, 0, 0]))[0]
    prev = -polygon_rows(kin, q_cmd)[1].min()
    for _ in range(200):
        res = ik.step(q_cmd, None, IkReference(target, np.zeros(3)), q_cmd)
        assert res.ok
        q_cmd = res.q_cmd
        over = -polygon_rows(kin, q_cmd)[1].min()
        # At least the recovery rate while outside; once inside it stays inside.
        assert over <= max(prev - recovery * DT, 0.0) + 1e-12
        prev = over
    assert prev <= 0


# --------------------------------------------------------------------------- failures
class _Rows(Limit):
    """Fixed rows on dq, for forcing infeasibility."""

    name = "test_rows"

    def __init__(self, a, lo, up):
        self.a, self.lo, self.up = np.asarray(a, float), lo, up

    def rows(self, ctx: QpContext) -> LimitRows:
        return LimitRows(self.a, ca.SX(ca.DM(self.lo)), ca.SX(ca.DM(self.up)))


def _free(kin):
    return [BendConeLimit(), ConfigRateLimit(), MotorRateLimit()]


def test_nonfinite_input_holds_the_command_and_is_counted(kin):
    ik = IkSolver(kin, default_tasks(), default_limits(), DT, codegen=False)
    q = np.array([0.2, 0.1, 0.0, -0.1, 0.3, 0.0])
    ref = IkReference(kin.tip(q)[0] + 0.01, np.zeros(3))
    good = ik.step(q, None, ref, q)
    assert good.ok and np.abs(good.dq).max() > 0
    bad_q = q.copy()
    bad_q[3] = np.nan
    res = ik.step(bad_q, None, ref, good.q_cmd)
    assert not res.ok and res.status == "nonfinite_input"
    np.testing.assert_array_equal(res.dq, 0.0)
    np.testing.assert_array_equal(res.q_cmd, good.q_cmd)
    res = ik.step(q, None, IkReference(np.array([np.inf, 0, 0]), np.zeros(3)), good.q_cmd)
    assert res.status == "nonfinite_input"
    # A non-finite command falls back to the last good one.
    res = ik.step(q, None, ref, np.full(6, np.nan))
    np.testing.assert_array_equal(res.q_cmd, good.q_cmd)
    assert ik.failures == 3 and ik.status_counts["nonfinite_input"] == 3
    assert ik.step(q, None, ref, good.q_cmd).ok  # recovers on the next good tick


def test_nonfinite_command_is_caught_even_where_only_limits_see_it(kin):
    # Without a posture term q_cmd enters only the bounds, which clip NaN away.
    ik = IkSolver(kin, [TipPositionTask()], default_limits(), DT, codegen=False)
    q = np.array([0.2, 0.1, 0.0, -0.1, 0.3, 0.0])
    ref = IkReference(kin.tip(q)[0] + 0.01, np.zeros(3))
    good = ik.step(q, None, ref, q)
    bad = q.copy()
    bad[0] = np.nan
    res = ik.step(q, None, ref, bad)
    assert res.status == "nonfinite_input"
    np.testing.assert_array_equal(res.q_cmd, good.q_cmd)


def test_nonfinite_command_without_history_is_an_error(kin):
    ik = IkSolver(kin, default_tasks(), default_limits(), DT, codegen=False)
    q = np.zeros(6)
    with pytest.raises(SolverError, match="not finite"):
        ik.step(q, None, IkReference(kin.tip(q)[0], np.zeros(3)), np.full(6, np.nan))


def test_infeasible_problem_holds_the_command_and_is_counted(kin):
    s = Q_DOT * DT
    e0 = np.eye(6)[0]
    # dq_0 >= 0.5 s and dq_0 + dq_1 <= -1.6 s force dq_1 <= -2.1 s, outside the box.
    lim = _Rows([e0, e0 + np.eye(6)[1]], [0.5 * s, -np.inf], [np.inf, -1.6 * s])
    ik = IkSolver(kin, default_tasks(), [*_free(kin), lim], DT, codegen=False)
    q = np.array([0.2, 0.1, 0.0, -0.1, 0.3, 0.0])
    ref = IkReference(kin.tip(q)[0], np.zeros(3))
    for _ in range(3):
        res = ik.step(q, None, ref, q)
        assert not res.ok and res.status == "primal_infeasible"
        np.testing.assert_array_equal(res.q_cmd, q)
        np.testing.assert_array_equal(res.dq, 0.0)
    assert ik.failures == 3 and ik.summary()["status_counts"] == {"primal_infeasible": 3}


def test_empty_bounds_hold_the_command(kin):
    s = Q_DOT * DT
    e0 = np.eye(6)[0]
    lim = _Rows([e0, e0], [0.5 * s, -np.inf], [np.inf, -0.5 * s])  # merged: l > u
    ik = IkSolver(kin, default_tasks(), [*_free(kin), lim], DT, codegen=False)
    q = np.zeros(6)
    res = ik.step(q, None, IkReference(kin.tip(q)[0], np.zeros(3)), q)
    assert res.status == "empty_bounds" and not res.ok and ik.failures == 1


def test_bad_configuration_is_named(kin):
    with pytest.raises(SolverError, match="reference.position"):
        ik = IkSolver(kin, default_tasks(), default_limits(), DT, codegen=False)
        ik.step(np.zeros(6), None, IkReference(), np.zeros(6))
    with pytest.raises(ConfigError, match="facets"):
        BendConeLimit(facets=2)
    with pytest.raises(ConfigError, match="weight"):
        TipPositionTask(weight=-1.0)
    with pytest.raises(ConfigError, match="tasks"):
        IkSolver(kin, [], default_limits(), DT, codegen=False)
    with pytest.raises(ConfigError, match="matrix"):
        IkSolver(kin, default_tasks(), [_Rows(np.ones((1, 4)), [0.0], [1.0])], DT,
                 codegen=False)


# --------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("sag", [0.0, 0.15])
@pytest.mark.parametrize("posture_gain", [0.0, 1.0])
def test_closed_loop_converges_on_a_static_target(kin, sag, posture_gain):
    """The exact kinematics as the robot; with sag the robot bends less than commanded
    (a payload), and the integral on q_cmd must make up for it."""
    rng = np.random.default_rng(7)
    q_goal = _random_q(rng, kin, 0.6)
    target = kin.tip(q_goal)[0]
    tasks = [TipPositionTask(), PostureTask(gain=posture_gain)]
    ik = IkSolver(kin, tasks, default_limits(), DT, codegen=False)
    q_cmd = np.zeros(6)
    for _ in range(2000):
        q_robot = (1.0 - sag) * q_cmd  # what the estimator sees
        res = ik.step(q_robot, None, IkReference(target, np.zeros(3)), q_cmd)
        assert res.ok
        q_cmd = res.q_cmd
    err = np.linalg.norm(kin.tip((1.0 - sag) * q_cmd)[0] - target)
    if posture_gain == 0.0:
        assert err < 1e-9
    else:
        # The posture pull balances the tracking term at w_q^2 K_q |q| ~ w_p^2 K_p J' dx,
        # i.e. dx of order 1e-5 m with the default weights.
        assert err < 1e-4
    if sag:
        assert np.linalg.norm(q_cmd) > np.linalg.norm((1 - sag) * q_cmd) + 0.05


def test_stats_record_every_solve(kin):
    ik = IkSolver(kin, default_tasks(), default_limits(), DT, history=50, codegen=False)
    q = np.zeros(6)
    centre = kin.tip(q)[0]
    for k in range(80):
        pos, vel = _circle(k * DT, centre, 0.05)
        q = ik.step(q, None, IkReference(pos, vel), q).q_cmd
    s = ik.summary()
    assert s["solves"] == 80 and s["status_counts"] == {"solved": 80}
    assert 0 < s["solve_us"]["median"] <= s["solve_us"]["p99"] <= s["solve_us"]["max"]
    assert s["step_us"]["median"] >= s["solve_us"]["median"]
    codes, solve_t, step_t = ik.recent()
    assert codes.shape == (50,) and np.all(codes == 1) and np.all(step_t >= solve_t)


def test_compiled_backend_matches_the_vm(kin, tmp_path, monkeypatch):
    monkeypatch.setenv("TDCR_CACHE_DIR", str(tmp_path))
    tasks = [TipPositionTask(), TipAttitudeTask(), PostureTask(), DampingTask(0.1)]
    fast = IkSolver(kin, tasks, default_limits(), DT)
    slow = IkSolver(kin, tasks, default_limits(), DT, codegen=False)
    if not fast.backend == "c":
        pytest.skip(f"no C backend here: {fast.backend}")
    assert list(tmp_path.glob("*.so"))
    q = np.array([0.3, 0.1, -0.2, 0.4, 0.5, -0.3])
    ref = IkReference(kin.tip(q)[0] + 0.02, np.array([0.1, 0, 0]), np.array([0.1, 0.2]), None)
    for a, b in zip(fast.problem(q, None, ref, q), slow.problem(q, None, ref, q), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(fast.step(q, None, ref, q).dq, slow.step(q, None, ref, q).dq,
                               atol=1e-12)


# --------------------------------------------------------------------------- tendon tension
@pytest.fixture(scope="module")
def elastic_kin() -> Kinematics:
    import dataclasses

    from hardware.description import Tendons

    d = load_description()
    d = dataclasses.replace(
        d, tendons=Tendons(500.0, 0.05, 50.0, min_tension=35.0, max_tension=65.0),  # tight: binds
        backbone=dataclasses.replace(d.backbone, shell_bending_stiffness=0.25))
    return Kinematics(d)


@pytest.mark.parametrize("target", [(0.40, 0.0, 0.05), (0.0, -0.3, 0.2), (0.25, 0.25, 0.1)])
def test_tension_limit_keeps_every_tendon_taut_and_within_the_motor(elastic_kin, target):
    """Far targets push the command against the load-free tension bounds, never past them."""
    kin = elastic_kin
    tp = kin.desc.tendons
    limits = [BendConeLimit(), ConfigRateLimit(), MotorStrokeLimit(), MotorRateLimit(),
              TendonTensionLimit()]
    ik = IkSolver(kin, default_tasks(), limits, DT, codegen=False)
    q_cmd = np.zeros(6)
    t0, g = kin.tension_offset, kin.tension_matrix
    lo, hi = np.inf, -np.inf
    for _ in range(1500):
        res = ik.step(q_cmd, None, IkReference(np.array(target), np.zeros(3)), q_cmd)
        q_cmd = res.q_cmd
        t = t0 + g @ q_cmd
        lo, hi = min(lo, t.min()), max(hi, t.max())
    assert lo >= tp.min_tension - 1e-6 and hi <= tp.max_tension + 1e-6
    # it did press on a bound: the tension limit is what stopped the motion
    assert min(lo - tp.min_tension, tp.max_tension - hi) < 1e-3


class _InterruptedSolver:
    """The IK's OSQP solver, except that its solves end as a Ctrl-C would."""

    def __init__(self, real) -> None:
        self._real = real

    def __getattr__(self, name):
        return getattr(self._real, name)

    def solve(self):
        self._real.solve()

    @property
    def info(self):
        import types

        info = self._real.info
        return types.SimpleNamespace(**{k: getattr(info, k) for k in dir(info)
                                        if not k.startswith("_")} | {"status_val": 10})


def test_a_solve_interrupted_by_ctrl_c_raises_keyboard_interrupt(kin):
    """OSQP takes a SIGINT that lands inside a solve for itself (status
    "interrupted", measured with osqp 1.1.3 on a long solve). The IK hands it
    back to Python, so the run stops with a partial report instead of holding
    the command and counting a QP failure."""
    import signal

    ik = IkSolver(kin, default_tasks(), default_limits(), DT, codegen=False)
    q = np.array([0.2, 0.1, 0.0, -0.1, 0.3, 0.0])
    ref = IkReference(kin.tip(q)[0] + 0.01, np.zeros(3))
    assert ik.step(q, None, ref, q).ok
    ik._solver = _InterruptedSolver(ik._solver)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            ik.step(q, None, ref, q)
    finally:
        signal.signal(signal.SIGINT, old)
    assert ik.failures == 0
