"""Ruckig motor smoothing: limits, convergence, feed-forward, lag estimate, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from controller.smoothing import MotorSmoother
from hardware.description import load_description
from hardware.errors import ConfigError, SolverError

DT = 1e-3
VMAX, AMAX, JMAX = 6.0, 60.0, 2000.0


def _run(sm: MotorSmoother, targets, velocities, accelerations=None):
    pos, vel, acc = [], [], []
    for k in range(len(targets)):
        a = None if accelerations is None else accelerations[k]
        sm.update(targets[k], velocities[k], a)
        p, v, ac = sm.state()
        pos.append(p)
        vel.append(v)
        acc.append(ac)
    return np.array(pos), np.array(vel), np.array(acc)


def _assert_within_limits(pos, vel, acc, vmax, amax, jmax):
    assert np.all(np.abs(vel) <= vmax * (1 + 1e-9) + 1e-12)
    assert np.all(np.abs(acc) <= amax * (1 + 1e-9) + 1e-12)
    jerk = np.diff(np.vstack([np.zeros((1, acc.shape[1])), acc]), axis=0) / DT
    assert np.all(np.abs(jerk) <= jmax * (1 + 1e-6) + 1e-9)
    # Positions integrate the velocities (no jumps).
    dp = np.diff(pos, axis=0)
    assert np.all(np.abs(dp) <= vmax * DT * (1 + 1e-9) + 1e-12)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    jump=st.floats(0.0, 20.0),
    speed=st.floats(0.0, 50.0),
    hold=st.integers(1, 200),
    given_acc=st.booleans(),
    interface=st.sampled_from(["velocity", "position"]),
)
# A target leaving at v_max with outward acceleration: its a^2 / (2 j) used to go uncapped.
@example(seed=1, jump=0.0, speed=42.0, hold=1, given_acc=True, interface="position")
def test_random_targets_never_exceed_the_limits(seed, jump, speed, hold, given_acc, interface):
    """Targets jump, move faster than v_max and carry any acceleration: the output obeys."""
    rng = np.random.default_rng(seed)
    n = 3
    vmax = np.array([6.0, 3.0, 10.0])
    amax = np.array([60.0, 20.0, 100.0])
    jmax = np.array([2000.0, 500.0, 5000.0])
    sm = MotorSmoother(n, DT, vmax, amax, jmax, interface=interface)
    ticks = 600
    targets, vels, accs = [], [], []
    tgt = np.zeros(n)
    for k in range(ticks):
        if k % hold == 0:
            tgt = jump * rng.uniform(-1, 1, n)
        v = speed * rng.uniform(-1, 1, n)
        targets.append(tgt + v * (k % hold) * DT)
        vels.append(v)
        accs.append(rng.uniform(-500, 500, n))
    pos, vel, acc = _run(sm, targets, vels, accs if given_acc else None)
    _assert_within_limits(pos, vel, acc, vmax, amax, jmax)
    assert sm.rejected == 0


@pytest.mark.parametrize("interface", ["velocity", "position"])
def test_reaches_a_static_target_and_stops(interface):
    sm = MotorSmoother(6, DT, VMAX, AMAX, JMAX, initial_position=np.full(6, 0.5),
                       interface=interface)
    target = np.array([3.0, -2.0, 0.5, 0.0, 1.0, -0.7])
    for _ in range(3000):
        sm.update(target, np.zeros(6))
    p, v, a = sm.state()
    np.testing.assert_allclose(p, target, atol=1e-9)
    np.testing.assert_allclose(v, 0.0, atol=1e-9)
    np.testing.assert_allclose(a, 0.0, atol=1e-9)
    # A 2.5 rad move takes at least 2.5 / 6 s: the 3 s here were enough, 0.3 s are not.
    sm.reset(np.full(6, 0.5))
    for _ in range(300):
        sm.update(target, np.zeros(6))
    assert np.abs(sm.position - target).max() > 0.5


def _sine(amp, w, t):
    return (amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t))


def test_position_interface_needs_the_acceleration_feed_forward():
    """Without a target acceleration ruckig must arrive at each streamed target with
    a = 0 and swings far off around reversals; the finite-difference feed-forward fixes it."""
    amp = np.arange(1, 7) * 0.25
    w = np.pi
    errs = {}
    for mode in ("zero", "difference", "exact"):
        p0, v0, _ = _sine(amp, w, 0.0)
        sm = MotorSmoother(6, DT, VMAX, AMAX, JMAX, initial_position=p0, interface="position")
        # Start on the trajectory: one tick at the initial velocity is enough to
        # make the transient irrelevant after a second.
        worst = 0.0
        for k in range(4000):
            p, v, a = _sine(amp, w, k * DT)
            if mode == "zero":
                sm.update(p, v, np.zeros(6))
            elif mode == "difference":
                sm.update(p, v)
            else:
                sm.update(p, v, a)
            if k > 1000:
                worst = max(worst, float(np.abs(sm.position - p).max()))
        errs[mode] = worst
    assert errs["difference"] < 0.1 * errs["zero"]
    assert errs["difference"] < 0.02  # rad
    assert abs(errs["difference"] - errs["exact"]) < 0.2 * errs["exact"] + 1e-4


def test_lag_estimate_is_the_windowed_least_squares_fit():
    """Recompute tau = sum(e . v) / sum(v . v) per window from the recorded signals."""
    amp = np.array([0.8, -0.5, 0.3])
    w = 2 * np.pi * 0.7
    window = 250
    sm = MotorSmoother(3, DT, VMAX, AMAX, JMAX, initial_position=np.zeros(3),
                       lag_window=window * DT)
    n = 4000
    tgt, vel, out = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        p, v, _ = _sine(amp, w, k * DT)
        tgt[k], vel[k] = p, v
        out[k] = sm.update(p, v, np.zeros(3))  # no acceleration: a visible lag
    e = tgt - out
    expect = [np.sum(e[i : i + window] * vel[i : i + window])
              / np.sum(vel[i : i + window] ** 2) for i in range(0, n, window)]
    np.testing.assert_allclose([wnd.lag for wnd in sm.windows], expect, rtol=1e-9)
    np.testing.assert_allclose([wnd.t_end for wnd in sm.windows],
                               (np.arange(n // window) + 1) * window * DT)
    s = sm.lag_summary()
    assert s["lag_mean_s"] == pytest.approx(np.mean(expect))
    assert s["lag_max_s"] == pytest.approx(np.max(expect))
    assert s["error_rms_rad"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert s["error_max_rad"] == pytest.approx(np.abs(e).max())


def test_lag_windows_kept_are_bounded_and_the_summary_covers_every_window():
    """A long run keeps only the latest windows (constant memory); the summary is over all."""
    amp = np.array([0.8, -0.5, 0.3])
    w = 2 * np.pi * 0.7
    window = 20
    keep = 16
    sm = MotorSmoother(3, DT, VMAX, AMAX, JMAX, initial_position=np.zeros(3),
                       lag_window=window * DT, keep_windows=keep)
    full = MotorSmoother(3, DT, VMAX, AMAX, JMAX, initial_position=np.zeros(3),
                         lag_window=window * DT, keep_windows=10_000)
    n = 4000
    for k in range(n):
        p, v, _ = _sine(amp, w, k * DT)
        sm.update(p, v, np.zeros(3))
        full.update(p, v, np.zeros(3))
    assert len(full.windows) > 10 * keep  # the reference kept every window
    assert list(sm.windows) == list(full.windows)[-keep:]
    s, f = sm.lag_summary(), full.lag_summary()
    assert s["windows"] == len(full.windows)
    assert s["lag_mean_s"] == pytest.approx(np.mean([x.lag for x in full.windows]), rel=1e-12)
    assert s["lag_max_s"] == max(x.lag for x in full.windows)
    assert s == f
    with pytest.raises(ConfigError, match="keep_windows"):
        MotorSmoother(3, DT, VMAX, AMAX, JMAX, keep_windows=0)


def test_lag_is_small_with_feed_forward_and_matches_a_delay_fit():
    """A reachable stream with velocity (and finite-difference acceleration) feed-forward
    is followed with almost no lag once the start-up transient is over; the estimate
    agrees with the delay that best aligns the signals."""
    amp, w = 0.6, 2 * np.pi * 0.5
    n = 5000
    sm = MotorSmoother(1, DT, VMAX, AMAX, JMAX, lag_window=0.5)
    tgt, out = np.empty(n), np.empty(n)
    for k in range(n):
        p, v, _ = _sine(amp, w, k * DT)  # starts at full speed: a transient at first
        tgt[k] = p
        out[k] = sm.update(np.array([p]), np.array([v]))[0]
    delays = np.arange(-20, 100)
    def best_delay(part):
        cost = [np.mean((out[part] - np.roll(tgt, d)[part]) ** 2) for d in delays]
        return delays[int(np.argmin(cost))] * DT
    first = sm.windows[0].lag
    assert first > 3 * DT  # the start-up transient is seen as lag...
    assert abs(first - best_delay(slice(0, 500))) < 0.5 * first
    later = np.array([wnd.lag for wnd in sm.windows if wnd.t_end > 1.5])
    assert np.abs(later).max() <= 2 * DT  # ...and then the lag vanishes
    assert abs(best_delay(slice(1500, n))) <= 2 * DT


def test_velocity_interface_does_not_swing_around_a_moving_target():
    """A target at constant speed that suddenly slows, as an IK command does on a rate
    limit: the position interface, treating each target as a fixed state, loops back
    through it; the velocity interface follows."""
    worst = {}
    for interface in ("velocity", "position"):
        sm = MotorSmoother(1, DT, VMAX, AMAX, JMAX, interface=interface)
        p, errs = 0.0, []
        for k in range(1500):
            v = -3.0 if k < 300 else -2.6
            p += v * DT
            sm.update(np.array([p]), np.array([v]))
            errs.append(abs(p - sm.position[0]))
        worst[interface] = max(errs[500:])
    assert worst["velocity"] < 5e-3
    assert worst["position"] > 5 * worst["velocity"]


def test_no_lag_estimate_at_rest():
    sm = MotorSmoother(2, DT, VMAX, AMAX, JMAX, lag_window=0.1)
    for _ in range(500):
        sm.update(np.zeros(2), np.zeros(2))
    s = sm.lag_summary()
    assert s["windows"] == 0 and np.isnan(s["lag_mean_s"]) and s["error_max_rad"] == 0.0


def test_nonfinite_target_is_rejected_and_counted():
    sm = MotorSmoother(2, DT, VMAX, AMAX, JMAX)
    for _ in range(50):
        sm.update(np.array([1.0, -1.0]), np.zeros(2))
    before = sm.position.copy()
    sm.update(np.array([np.nan, 0.0]), np.zeros(2))
    sm.update(np.array([0.0, 0.0]), np.array([np.inf, 0.0]))
    assert sm.rejected == 2
    # It kept going toward the last good target instead of stopping or jumping.
    assert np.all(np.abs(sm.position - before) <= VMAX * 2 * DT)
    for _ in range(2000):
        sm.update(np.array([np.nan, np.nan]), np.zeros(2))
    np.testing.assert_allclose(sm.position, [1.0, -1.0], atol=1e-9)


def test_ruckig_failure_is_a_solver_error_naming_the_state():
    sm = MotorSmoother(2, DT, VMAX, AMAX, JMAX, interface="position")
    with pytest.raises(SolverError, match=r"current position .*target position \[1e\+20"):
        sm.update(np.array([1e20, 0.0]), np.zeros(2))


def test_configuration_from_the_description_and_bad_values():
    desc = load_description()
    m = desc.motors
    sm = MotorSmoother.from_description(desc, DT, interface="position")
    assert sm.n == desc.n_motors == 6 and sm.interface == "position"
    assert np.all(sm.max_velocity == m.max_velocity) and np.all(sm.max_jerk == m.max_jerk)
    sm.update(np.ones(6), np.zeros(6))
    np.testing.assert_array_equal(sm.velocity, sm.state()[1])
    assert np.all(sm.acceleration > 0)  # moving off toward the target
    with pytest.raises(ConfigError, match="interface"):
        MotorSmoother(6, DT, 1.0, 1.0, 1.0, interface="torque")
    with pytest.raises(ConfigError, match="max_jerk"):
        MotorSmoother(6, DT, 1.0, 1.0, -1.0)
    with pytest.raises(ConfigError, match="max_velocity"):
        MotorSmoother(2, DT, [1.0, np.nan], 1.0, 1.0)
    with pytest.raises(ConfigError, match="dt"):
        MotorSmoother(2, 0.0, 1.0, 1.0, 1.0)
    with pytest.raises(ConfigError, match="initial_position"):
        MotorSmoother(2, DT, 1.0, 1.0, 1.0, initial_position=[0.0])
