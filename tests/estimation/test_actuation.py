"""The actuation map of elastic tendons, against its equilibrium and the plant."""

import dataclasses
import math

import numpy as np
import pytest

from estimation.kinematics import (
    Kinematics,
    actuation_matrix,
    friction_winding,
    motor_matrix,
    motor_tendons,
    tendon_matrix,
    tendon_stiffness,
    tension_map,
    winding_matrix,
)
from hardware.description import RIGID_TENDONS, Tendons, load_description
from hardware.messages import MotorCommand
from hardware.sim.config import SimConfig
from hardware.sim.plant import SimRobot

ELASTIC = Tendons(axial_stiffness=500.0, lead_length=0.05, pretension=50.0, min_tension=5.0,
                  max_tension=100.0)


@pytest.fixture(scope="module")
def desc():
    d = load_description()
    return dataclasses.replace(d, tendons=ELASTIC,
                               backbone=dataclasses.replace(d.backbone,
                                                            shell_bending_stiffness=0.25))


def _random_q(desc, rng, frac=0.6):
    th = np.array([s.max_bend for s in desc.sections]) * frac * np.sqrt(rng.uniform(size=3))
    ph = rng.uniform(-math.pi, math.pi, 3)
    return np.stack([th * np.cos(ph), th * np.sin(ph)], -1).ravel()


def test_inextensible_tendons_give_the_geometric_map():
    d = dataclasses.replace(load_description(), tendons=RIGID_TENDONS)
    np.testing.assert_array_equal(actuation_matrix(d), motor_matrix(d))
    t0, g = tension_map(d)
    assert not g.any()


def test_stiffer_tendons_approach_the_geometric_map(desc):
    geo = motor_matrix(desc)
    gaps = []
    for ea in (5e2, 5e3, 5e4, 5e5):
        d = dataclasses.replace(desc, tendons=dataclasses.replace(ELASTIC, axial_stiffness=ea))
        gaps.append(float(np.abs(actuation_matrix(d) - geo).max()))
    assert all(b < a / 5 for a, b in zip(gaps, gaps[1:], strict=False))


def test_tensions_balance_each_sections_bending(desc):
    """-A_j^T T = E_j u_j in every section, with E_j from the backbone alone."""
    rng = np.random.default_rng(0)
    t0, g = tension_map(desc)
    a = tendon_matrix(desc)
    ei = desc.backbone.bending_stiffness
    for _ in range(5):
        q = _random_q(desc, rng)
        t = t0 + g @ q
        moment = -a.T @ t
        for j, sec in enumerate(desc.sections):
            crossing = sum(x.tendons for x in desc.sections[j:])
            gap = sec.length / (sec.mid_disks + 1)
            e = (ei - desc.tendons.pretension * crossing * gap**2 / 12.0) / sec.length
            np.testing.assert_allclose(moment[2 * j : 2 * j + 2], e * q[2 * j : 2 * j + 2],
                                       atol=1e-9)
        # the tensions are the cable law of the winding the map asks for
        alpha = actuation_matrix(desc) @ q
        k = tendon_stiffness(desc)
        np.testing.assert_allclose(t, t0 + k * (a @ q - winding_matrix(desc) @ alpha),
                                   atol=1e-9)


def test_plant_takes_the_commanded_configuration_and_tensions(desc):
    """No gravity, load or friction: alpha = M_e q puts the plant at q.

    The geometric map would leave each section short of its bend by the
    tendon stretch (here ~10 mm at the tip).
    """
    cfg = SimConfig()
    cfg = dataclasses.replace(
        cfg,
        loads=dataclasses.replace(cfg.loads, gravity=False, payload=0.0),
        tendons=dataclasses.replace(cfg.tendons, frictionloss=0.0, axial_stiffness=500.0,
                                    pretension=50.0, lead_length=0.05),
    )
    kin = Kinematics(desc)
    q = _random_q(desc, np.random.default_rng(3))
    t0, g = tension_map(desc)
    r = SimRobot(desc, cfg, seed=0)
    with r:
        for alpha, want in ((kin.motor_matrix @ q, "elastic"),
                            (kin.geometric_motor_matrix @ q, "geometric")):
            cmd = MotorCommand(r.time, alpha)
            for _ in range(2500):
                r.write(cmd)
                r.read()
            err = float(np.linalg.norm(np.array(r.truth().tip.position) - kin.tip(q)[0]))
            if want == "elastic":
                assert err < 2e-3
                np.testing.assert_allclose(r.tendon_tensions(), t0 + g @ q, atol=2.5)
            else:
                assert err > 5e-3


def test_friction_winding_restores_the_tension_difference(desc):
    """f / (k rho) of extra winding gives the pair back the 2 f friction takes."""
    d = dataclasses.replace(desc, tendons=dataclasses.replace(ELASTIC, friction=1.0))
    amp = friction_winding(d)
    k = tendon_stiffness(d)
    w = winding_matrix(d)
    for motor, (wound, released) in enumerate(motor_tendons(d)):
        # the pair's tension difference from winding this motor by amp
        pull = k[wound] * (-w[wound, motor]) * amp[motor]
        dt = pull + k[released] * w[released, motor] * amp[motor]
        assert dt == pytest.approx(2.0 * d.tendons.friction)
    assert not friction_winding(desc).any()  # no friction modelled
    rigid = dataclasses.replace(d, tendons=dataclasses.replace(RIGID_TENDONS, friction=1.0))
    assert not friction_winding(rigid).any()
