import numpy as np
import pytest

from hardware.errors import DataError
from hardware.sim.model import RodSpec
from hardware.sim.sorosim import DEFAULT_DATA, RODS, RodRelaxer, RodShape, load_shapes

STEEL = RODS["SpringSteelRodMuJoCo"]


def _shape(gravity=(0.0, 0.0, 0.0), tip_force=(0.0, 0.0, 0.0), tip_moment=(0.0, 0.0, 0.0)):
    z = np.zeros(3)
    return RodShape(np.array(gravity, float), z, z, np.array(tip_force, float),
                    np.array(tip_moment, float), np.zeros((14, 3)))


def test_small_deflections_match_euler_bernoulli():
    # file frame: the rod lies along x; loads along -z bend it in the x-z plane
    rod = RodSpec("stiff", 0.5, 2e-3, 200e9, 7870.0)
    relax = RodRelaxer(rod, 20)
    ei, length = rod.bending_stiffness, rod.length
    f = 0.5
    tip = relax.solve(_shape(tip_force=(0.0, 0.0, -f)))
    assert tip[2] == pytest.approx(-f * length**3 / (3 * ei), rel=0.01)
    w = rod.density * np.pi * rod.radius**2 * 9.81  # weight per length [N/m]
    tip = relax.solve(_shape(gravity=(0.0, -9.81, 0.0)))
    assert tip[1] == pytest.approx(-w * length**4 / (8 * ei), rel=0.02)
    mz = 0.05  # a tip moment about -y bends the rod toward -z: a circle of curvature M/EI
    tip = relax.solve(_shape(tip_moment=(0.0, mz, 0.0)))
    kappa = mz / ei
    assert tip[2] == pytest.approx(-(1 - np.cos(kappa * length)) / kappa, rel=0.01)


def test_reference_files_parse():
    for name, rod in RODS.items():
        shapes = load_shapes(DEFAULT_DATA / f"{name}_dataStatics.csv")
        assert len(shapes) == 500
        g = np.array([s.gravity for s in shapes])
        assert np.allclose(np.linalg.norm(g, axis=1), 9.81, atol=1e-3)
        # clamped at the origin along +x; the tip no further than the rod length
        assert np.allclose(shapes[0].stations[0], 0.0)
        assert np.all(np.linalg.norm([s.tip for s in shapes], axis=1) <= rod.length + 1e-3)


@pytest.mark.parametrize("name", sorted(RODS))
def test_rod_model_matches_sorosim_on_a_few_shapes(name):
    rod = RODS[name]
    shapes = load_shapes(DEFAULT_DATA / f"{name}_dataStatics.csv")[::125]
    relax = RodRelaxer(rod, 20)
    errs = [np.linalg.norm(relax.solve(s) - s.tip) / rod.length * 100 for s in shapes]
    defl = [np.linalg.norm(s.tip - [rod.length, 0, 0]) / rod.length * 100 for s in shapes]
    assert np.mean(errs) < 1.0
    assert np.mean(defl) > 5.0  # the shapes are far from straight: the check has teeth


def test_malformed_reference_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_shapes(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(DataError, match="header"):
        load_shapes(bad)
    src = (DEFAULT_DATA / "TPURodMuJoCo_dataStatics.csv").read_text().splitlines()
    cut = tmp_path / "cut.csv"
    cut.write_text("\n".join(src[:9]) + "\n")
    with pytest.raises(DataError, match="multiple of 6"):
        load_shapes(cut)
