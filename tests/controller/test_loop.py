"""The control loop on a PCC-exact robot: wiring, limits, failure holding, replay."""

import dataclasses
import json

import numpy as np
import pytest

from controller.experiments import experiment_from_dict
from controller.loop import ControlLoop
from controller.recording import SensorRecorder
from controller.replay import replay
from controller.runner import build_reference
from estimation.kinematics import Kinematics
from tests.controller.kinematic_robot import KinematicRobot

CIRCLE = {
    "name": "t",
    "controller": {"feedback": "tdcr", "calibration_s": 0.5},
    "reference": {"type": "circle", "centre": [0.0, 0.0, 0.42], "normal": [0, 0, 1],
                  "size": 0.06, "period": 4.0, "repeats": 1, "approach": 1.0, "stop": 0.2},
    "metrics": {"skip_s": 1.0},
}


def make(desc, raw, **robot_kw):
    # the exact robot has no friction, so the controller's model of it has none
    desc = dataclasses.replace(desc, tendons=dataclasses.replace(desc.tendons, friction=0.0))
    exp = experiment_from_dict(raw, "<test>")
    kin = Kinematics(desc)
    ref = build_reference(exp, kin)
    robot = KinematicRobot(desc, **robot_kw)
    robot.connect()
    return exp, kin, ref, robot


@pytest.mark.parametrize("feedback", ["paper", "tdcr", "fused", "tendon"])
def test_closed_loop_tracks_a_circle_on_an_exact_robot(desc, feedback):
    raw = json.loads(json.dumps(CIRCLE))
    raw["controller"]["feedback"] = feedback
    exp, kin, ref, robot = make(desc, raw)
    loop = ControlLoop(exp, robot, kin, ref)
    res = loop.run(ref.duration)
    assert res.complete and res.health["qp_failures"] == 0
    tr = res.stats.tracking_block()
    # Exact robot, ideal IMUs: tracking is limited by the smoother's lag only.
    assert tr["tip_rmse_mm"] < 2.0, tr
    est = res.stats.estimation_block()
    assert est["tendon"]["tip_rmse_mm"] < 0.01
    for name in ("tdcr", "fused"):
        assert est[name]["tip_rmse_mm"] < 2.0, (name, est[name])
    # The published EKF follows its accelerometers within ~50 ms, so even the
    # gentle accelerations of this circle show in its estimate.
    assert est["paper"]["tip_rmse_mm"] < 10.0, est["paper"]
    assert res.tick_s.size == res.ticks and len(res.trace) > 0
    # The cycle is the tick plus the work after the write (side estimators, scoring).
    assert res.cycle_s.size == res.ticks and np.all(res.cycle_s >= res.tick_s)
    block = res.cycle_block()
    assert block["cycle_us_median"] >= float(np.median(res.tick_s)) * 1e6
    if feedback in ("paper", "tdcr"):
        # After calibration every frame's feedback part ran as the one compiled call.
        after = res.ticks - round(exp.controller.calibration_s * exp.controller.rate_hz)
        assert loop.bank.fast_frames >= after - 1


def test_commands_never_exceed_motor_limits(desc):
    exp, kin, ref, robot = make(desc, CIRCLE)
    cmds = []
    orig = robot.write

    def spy(cmd):
        cmds.append(cmd.angles.copy())
        return orig(cmd)

    robot.write = spy
    ControlLoop(exp, robot, kin, ref).run(ref.duration)
    a = np.array(cmds)
    dt = 1e-3
    mot = desc.motors
    assert np.all(np.abs(a) <= mot.stroke + 1e-9)
    v = np.diff(a, axis=0) / dt
    assert np.all(np.abs(v) <= mot.max_velocity * (1 + 1e-6) + 1e-9)


def test_nan_samples_are_rejected_counted_and_harmless(desc):
    exp, kin, ref, robot = make(desc, CIRCLE, nan_every=50)
    res = ControlLoop(exp, robot, kin, ref).run(ref.duration)
    assert res.complete
    assert res.health["samples_rejected"] == robot.samples // 50
    assert res.stats.tracking_block()["tip_rmse_mm"] < 2.0


def test_interrupt_keeps_partial_results(desc):
    exp, kin, ref, robot = make(desc, CIRCLE)
    loop = ControlLoop(exp, robot, kin, ref)
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        if calls["n"] == 2000:
            raise KeyboardInterrupt
        return False

    res = loop.run(ref.duration, should_stop=stop)
    assert not res.complete and "Ctrl-C" in res.stop_reason
    assert res.ticks == 1999 and res.tick_s.size == 1999


def test_replay_reproduces_estimation_metrics_exactly(desc, tmp_path):
    import tomli_w

    from controller.report import build_report, write_report

    exp, kin, ref, robot = make(desc, CIRCLE, nan_every=97)
    (tmp_path / "config.toml").write_text(tomli_w.dumps(exp.raw))
    rec = SensorRecorder(tmp_path, desc.n_imus, desc.n_motors, chunk=512)
    res = ControlLoop(exp, robot, kin, ref, recorder=rec).run(ref.duration)
    rec.close()
    write_report(build_report(exp, "test", tmp_path, res), tmp_path / "report.json")
    out = replay(tmp_path)
    orig = json.loads((tmp_path / "report.json").read_text())["estimation"]
    for name in ("tendon", "paper", "tdcr", "fused"):
        assert out["estimation"][name]["tip_rmse_mm"] == orig[name]["tip_rmse_mm"]
        assert out["estimation"][name]["tip_max_mm"] == orig[name]["tip_max_mm"]
