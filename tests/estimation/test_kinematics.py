import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimation.kinematics import (
    Kinematics,
    arc_np,
    from_theta_phi,
    motor_matrix,
    motor_tendons,
    tendon_matrix,
    to_theta_phi,
)
from tests.conftest import make_robot

RNG = np.random.default_rng(7)


def vee(m):
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


def random_q(desc, rng=RNG, scale=0.9):
    q = []
    for s in desc.sections:
        th = rng.uniform(0, scale * s.max_bend)
        ph = rng.uniform(-math.pi, math.pi)
        q += [th * math.cos(ph), th * math.sin(ph)]
    return np.array(q)


@pytest.fixture(scope="module")
def kin(desc):
    return Kinematics(desc)


@pytest.mark.parametrize("q_kind", ["zero", "tiny", "random", "random2"])
def test_position_and_angular_jacobians_match_finite_differences(kin, desc, q_kind):
    q = {"zero": np.zeros(6), "tiny": np.full(6, 3e-4),
         "random": random_q(desc), "random2": random_q(desc)}[q_kind]
    jp, jw = kin.jacobians(q)
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        p1, r1 = kin.tip(q + e)
        p0, r0 = kin.tip(q - e)
        np.testing.assert_allclose(jp[:, k], (p1 - p0) / (2 * h), atol=1e-7)
        _, r = kin.tip(q)
        w = vee((r1 - r0) / (2 * h) @ r.T)
        np.testing.assert_allclose(jw[:, k], w, atol=1e-7)
    assert np.all(np.isfinite(jp)) and np.all(np.isfinite(jw))


def test_end_disk_and_roll_pitch_jacobians_match_finite_differences(kin, desc):
    q = random_q(desc)
    jw_all = np.asarray(kin.f_jac_ends(q))
    rp, jrp = (np.asarray(x) for x in kin.f_rp(q))
    h = 1e-6
    _, rots = kin.end_frames(q)
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        _, r1 = kin.end_frames(q + e)
        _, r0 = kin.end_frames(q - e)
        for i in range(3):
            w = vee((r1[i] - r0[i]) / (2 * h) @ rots[i].T)
            np.testing.assert_allclose(jw_all[3 * i:3 * i + 3, k], w, atol=1e-7)
        rp1 = np.asarray(kin.f_rp(q + e)[0]).ravel()
        rp0 = np.asarray(kin.f_rp(q - e)[0]).ravel()
        np.testing.assert_allclose(jrp[:, k], (rp1 - rp0) / (2 * h), atol=1e-7)


def test_straight_pose(kin, desc):
    p, r = kin.tip(np.zeros(6))
    np.testing.assert_allclose(p, [0, 0, desc.total_length], atol=1e-15)
    np.testing.assert_allclose(r, np.eye(3), atol=1e-15)


@pytest.mark.parametrize("phi", [0.0, math.pi / 2, 2.0])
def test_quarter_circle_closed_form(phi):
    one = make_robot(1)
    kin = Kinematics(one)
    L = one.sections[0].length
    p, r = kin.tip(from_theta_phi(np.array([math.pi / 2]), np.array([phi])))
    d = 2 * L / math.pi
    np.testing.assert_allclose(p, [d * math.cos(phi), d * math.sin(phi), d], atol=1e-12)
    # The tip's z axis is horizontal, pointing along the bending direction.
    np.testing.assert_allclose(r[:, 2], [math.cos(phi), math.sin(phi), 0], atol=1e-12)


def test_bending_toward_x_is_rotation_about_y():
    r, _ = arc_np(np.array([0.3, 0.0]), 0.1)
    np.testing.assert_allclose(r, [[math.cos(0.3), 0, math.sin(0.3)], [0, 1, 0],
                                   [-math.sin(0.3), 0, math.cos(0.3)]], atol=1e-14)


def test_disks_lie_on_the_arc_and_compose(kin, desc):
    q = random_q(desc)
    pd, rd = kin.disk_frames(q)
    pe, re = kin.end_frames(q)
    ends = [j for j, d in enumerate(kin.disks) if d.is_end]
    np.testing.assert_allclose(pd[ends], pe, atol=1e-14)
    np.testing.assert_allclose(rd[ends], re, atol=1e-14)
    # Composition: product of per-section numpy transforms gives the same tip.
    rot, pos = np.eye(3), np.zeros(3)
    for i, s in enumerate(desc.sections):
        ri, pi = arc_np(q[2 * i:2 * i + 2], s.length)
        pos, rot = pos + rot @ pi, rot @ ri
    p, r = kin.tip(q)
    np.testing.assert_allclose(p, pos, atol=1e-14)
    np.testing.assert_allclose(r, rot, atol=1e-14)
    # Every disk of section 0 lies on its circle of radius L/theta through the base.
    th, ph = to_theta_phi(q)
    rad = desc.sections[0].length / th[0]
    centre = rad * np.array([math.cos(ph[0]), math.sin(ph[0]), 0])
    for j, d in enumerate(kin.disks):
        if d.section == 0:
            assert np.linalg.norm(pd[j] - centre) == pytest.approx(rad, rel=1e-12)
    for rr in rd:
        np.testing.assert_allclose(rr.T @ rr, np.eye(3), atol=1e-13)
        assert np.linalg.det(rr) == pytest.approx(1.0)


def routed_length(desc, q, tendon_section, sigma, radius, per_section=400):
    """Length of a tendon through holes on many virtual disks along the PCC arcs."""
    pts = [np.array([radius * math.cos(sigma), radius * math.sin(sigma), 0.0])]
    rot, pos = np.eye(3), np.zeros(3)
    hole = np.array([radius * math.cos(sigma), radius * math.sin(sigma), 0.0])
    for i in range(tendon_section + 1):
        s = desc.sections[i]
        u = q[2 * i:2 * i + 2]
        for j in range(1, per_section + 1):
            f = j / per_section
            rf, pf = arc_np(f * u, f * s.length)
            pts.append(pos + rot @ pf + rot @ rf @ hole)
        ri, pi = arc_np(u, s.length)
        pos, rot = pos + rot @ pi, rot @ ri
    pts_a = np.array(pts)
    return float(np.sum(np.linalg.norm(np.diff(pts_a, axis=0), axis=1)))


@pytest.mark.parametrize("n,tendons,act", [(3, 4, "push_pull"), (2, 3, "independent")])
def test_tendon_map_matches_routed_path_length(n, tendons, act):
    desc = make_robot(n, tendons, act)
    a = tendon_matrix(desc)
    q = random_q(desc)
    k = 0
    for si, s in enumerate(desc.sections):
        for sigma in s.tendon_angles:
            l0 = routed_length(desc, np.zeros(desc.n_q), si, sigma, s.tendon_radius)
            lq = routed_length(desc, q, si, sigma, s.tendon_radius)
            assert lq - l0 == pytest.approx(a[k] @ q, abs=2e-6)
            k += 1


def test_motor_matrix_push_pull_and_block_lower_triangular(desc):
    m = motor_matrix(desc)
    a = tendon_matrix(desc)
    rho = desc.motors.spool_radius
    assert m.shape == (6, 6)
    # Upper blocks vanish: a motor of section i is unaffected by distal sections.
    for i in range(3):
        assert np.all(m[2 * i:2 * i + 2, 2 * i + 2:] == 0)
    q = random_q(desc)
    for mi, (wind, release) in enumerate(motor_tendons(desc)):
        assert m[mi] @ q == pytest.approx(-(a[wind] @ q) / rho)
        assert release is not None and a[release] @ q == pytest.approx(-(a[wind] @ q))
    # The conventional estimator's inverse exists.
    np.testing.assert_allclose(np.linalg.solve(m, m @ q), q, atol=1e-12)


def test_three_tendon_independent_motor_map_has_full_column_rank():
    d = make_robot(2, 3, "independent")
    m = motor_matrix(d)
    assert m.shape == (6, 4) and np.linalg.matrix_rank(m) == 4


@settings(max_examples=300, deadline=None)
@given(st.floats(0, 1e-3), st.floats(-math.pi, math.pi))
def test_theta_phi_round_trip_near_zero(theta, phi):
    q = from_theta_phi(np.array([theta]), np.array([phi]))
    th, ph = to_theta_phi(q)
    assert th[0] == pytest.approx(theta, abs=1e-15)
    np.testing.assert_allclose(from_theta_phi(th, ph), q, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(st.floats(-2e-3, 2e-3), st.floats(-2e-3, 2e-3))
def test_arc_is_smooth_through_the_series_switch(ux, uy):
    # Exact formula in extended precision vs the switched implementation.
    r, p = arc_np(np.array([ux, uy]), 0.15)
    t = math.hypot(ux, uy)
    if t > 0:
        c = (1 - math.cos(t)) / t**2 if t > 1e-4 else 0.5 - t**2 / 24
        s = math.sin(t) / t
    else:
        c, s = 0.5, 1.0
    np.testing.assert_allclose(p, 0.15 * np.array([c * ux, c * uy, s]), atol=1e-13)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-14)


def test_casadi_and_numpy_agree_on_random_configurations(kin, desc):
    for _ in range(20):
        q = random_q(desc)
        pts = kin.backbone(q, per_section=5)
        pd, _ = kin.disk_frames(q)
        np.testing.assert_allclose(pts[1:], pd, atol=1e-13)


def test_roll_pitch_jacobian_is_finite_at_ninety_degrees_pitch(kin):
    # Bending the base section by 90 deg toward +x pitches the tip to 90 deg.
    q = np.array([math.pi / 2, 0, 0, 0, 0, 0])
    rp, jac = (np.asarray(x) for x in kin.f_rp(q))
    assert rp.ravel()[1] == pytest.approx(math.pi / 2)
    assert np.all(np.isfinite(jac))
