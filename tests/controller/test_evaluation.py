"""The plot trace keeps bounded memory; metrics do not depend on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.evaluation import Evaluator, Trace
from estimation.kinematics import Kinematics
from hardware.messages import GroundTruth, Pose
from trajectories.base import Kind, Reference, ReferenceSample

NAMES = ("a", "b")


def offer(tr: Trace, k: int) -> None:
    """Offer row k: t = k / 50, every column a function of k."""
    x = float(k)
    tr.add(x / 50.0, np.array([x, 2 * x, 3 * x]), np.array([-x, x]), np.array([x, x, x]),
           (0.5 * x, -0.5 * x), 0.01 * k, {"a": np.full(3, x), "b": np.full(3, -x)},
           {"a": x, "b": 2 * x})


def test_trace_keeps_every_row_within_its_budget():
    tr = Trace(NAMES, budget=64)
    for k in range(50):
        offer(tr, k)
    a = tr.arrays()
    assert len(tr) == 50 and tr.stride == 1
    assert np.array_equal(a["t"], np.arange(50) / 50.0)
    assert np.array_equal(a["ref"][:, 1], 2.0 * np.arange(50))
    assert np.array_equal(a["est"]["b"][:, 2], -np.arange(50.0))
    assert np.array_equal(a["err"]["b"], 2.0 * np.arange(50))
    assert np.allclose(a["payload_kg"], 0.01 * np.arange(50))


@pytest.mark.parametrize("offered", [65, 128, 129, 1000, 4097])
def test_trace_never_exceeds_its_budget_and_stays_evenly_spaced(offered):
    budget = 64
    tr = Trace(NAMES, budget=budget)
    buf = tr._buf
    for k in range(offered):
        offer(tr, k)
    assert tr._buf is buf  # no reallocation: the memory is fixed
    n = len(tr)
    assert budget // 2 <= n <= budget
    s = tr.stride
    # Power-of-two stride, just enough to fit the offered rows into the budget.
    assert s & (s - 1) == 0 and math.ceil(offered / s) <= budget
    assert s == 1 or math.ceil(offered / (s // 2)) > budget
    a = tr.arrays()
    kept = np.arange(0, offered, s)
    assert np.array_equal(a["t"], kept / 50.0)  # rows 0, s, 2s, ... in order
    assert np.array_equal(a["truth_rp"][:, 1], -0.5 * kept)
    assert np.array_equal(a["est"]["a"][:, 0], kept.astype(float))
    assert np.array_equal(a["err"]["a"], kept.astype(float))


def test_trace_budget_is_checked():
    with pytest.raises(ValueError, match="budget"):
        Trace(NAMES, budget=3)
    with pytest.raises(ValueError, match="budget"):
        Trace(NAMES, budget=0)


def test_none_references_are_nan():
    tr = Trace(NAMES)
    tr.add(0.0, None, None, np.zeros(3), (0.0, 0.0), 0.0, {"a": np.zeros(3), "b": np.zeros(3)},
           {"a": 0.0, "b": 0.0})
    a = tr.arrays()
    assert np.isnan(a["ref"]).all() and np.isnan(a["ref_rp"]).all()


class _Fixed:
    """A constant tip-position reference."""

    kind: Kind = "position"
    duration = 1e9

    def __init__(self, p: np.ndarray) -> None:
        self.p = p

    def sample(self, t: float) -> ReferenceSample:
        return ReferenceSample(t, self.p, np.zeros(3), None, None)


def test_metrics_do_not_depend_on_the_trace_budget(desc):
    kin = Kinematics(desc)
    names = ("paper", "tendon")
    rng = np.random.default_rng(3)
    ref: Reference = _Fixed(np.array([0.0, 0.0, 0.4]))
    big = Evaluator(kin, names, ref, "paper", t0=0.0)
    small = Evaluator(kin, names, ref, "paper", t0=0.0)
    small.trace = Trace(names, budget=8)
    for k in range(400):
        q = {"paper": 0.1 * rng.standard_normal(6), "tendon": 0.1 * rng.standard_normal(6)}
        p, r = kin.tip(0.1 * rng.standard_normal(6))
        w = math.sqrt(max(1e-12, 1.0 + np.trace(r))) / 2.0
        quat = (w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                (r[1, 0] - r[0, 1]) / (4 * w))
        gt = GroundTruth(k / 240.0, Pose(tuple(p), quat), ())
        big.on_truth(gt, q, True)
        small.on_truth(gt, q, True)
    assert len(small.trace) <= 8 < len(big.trace)
    assert big.stats.estimation_block() == small.stats.estimation_block()
    assert big.stats.tracking_block() == small.stats.tracking_block()
    assert big.stats.estimation["paper"].n == 400


def _quat(r: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return (float(w), float(x), float(y), float(z))


def _truth_with_disks(kin: Kinematics, q: np.ndarray, tip_shift=(0.0, 0.0, 0.0)) -> GroundTruth:
    """A capture whose end disks are the PCC ones of q (other disks unused)."""
    pos, rot = (np.asarray(x) for x in kin.f_ends(q))  # (3, n), (3, 3n)
    ends = [j for j, d in enumerate(kin.disks) if d.is_end]
    disks = [Pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))] * len(kin.disks)
    for i, j in enumerate(ends):
        disks[j] = Pose(tuple(pos[:, i]), _quat(rot[:, 3 * i : 3 * i + 3]))
    p, r = kin.tip(q)
    return GroundTruth(0.0, Pose(tuple(np.asarray(p) + tip_shift), _quat(r)), tuple(disks))


def test_bend_error_and_pcc_floor_against_the_truth_end_disks(desc):
    kin = Kinematics(desc)
    q_true = np.array([0.3, 0.2, -0.4, 0.3, 0.5, 0.1])
    ref: Reference = _Fixed(np.array([0.0, 0.0, 0.4]))
    ev = Evaluator(kin, ("exact", "off"), ref, "exact", t0=0.0)
    delta = np.array([0.0, 0.0, 0.003, -0.004, 0.0, 0.0])  # 5 mrad on section 2 only
    # the truth tip 4 mm away from the PCC tip of its own disks: a non-PCC shape
    gt = _truth_with_disks(kin, q_true, tip_shift=(0.0, 0.004, 0.0))
    ev.on_truth(gt, {"exact": q_true, "off": q_true + delta}, True)
    est = ev.stats.estimation_block()
    assert est["exact"]["bend_rmse_mrad"] == pytest.approx(0.0, abs=1e-6)
    # reports round to 1e-4
    assert est["off"]["bend_rmse_mrad"] == pytest.approx(5.0 / math.sqrt(3.0), abs=1e-4)
    assert ev.stats.model_block()["pcc_tip_rmse_mm"] == pytest.approx(4.0, abs=1e-4)
    assert est["exact"]["tip_rmse_mm"] == pytest.approx(4.0, abs=1e-4)


def test_captures_without_disks_score_no_bends(desc):
    kin = Kinematics(desc)
    ev = Evaluator(kin, ("a",), _Fixed(np.zeros(3)), "a", t0=0.0)
    p, r = kin.tip(np.zeros(6))
    ev.on_truth(GroundTruth(0.0, Pose(tuple(p), _quat(r)), ()), {"a": np.zeros(6)}, True)
    assert ev.stats.estimation_block()["a"]["bend_rmse_mrad"] is None
    assert ev.stats.model_block()["samples"] == 0
