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
