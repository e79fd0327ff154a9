import dataclasses
import math

import numpy as np
import pytest

from estimation.kinematics import Kinematics
from hardware.errors import ConfigError, SimulationError, TdcrError
from hardware.messages import MotorCommand
from hardware.sim.config import Integration, SimConfig
from hardware.sim.plant import SimRobot
from tests.hardware.test_sim_model import robot


def _cfg(**tables):
    cfg = SimConfig()
    for name, values in tables.items():
        cfg = dataclasses.replace(cfg, **{name: dataclasses.replace(getattr(cfg, name),
                                                                    **values)})
    return cfg


def hold(r: SimRobot, alpha, seconds: float):
    frames = []
    cmd = MotorCommand(r.time, np.asarray(alpha, dtype=float))
    for _ in range(int(round(seconds * 1000))):
        r.write(cmd)
        frames.append(r.read())
    return frames


@pytest.fixture(scope="module")
def desc():
    return robot(3, 4)


@pytest.fixture(scope="module")
def kin(desc):
    return Kinematics(desc)


def test_tendons_stay_taut_at_rest_with_pretension(desc):
    r = SimRobot(desc, _cfg(), seed=1)
    with r:
        hold(r, np.zeros(desc.n_motors), 0.2)
        t = r.tendon_tensions()
        pre = r.cfg.tendons.pretension
        assert np.all(t > 0.5 * pre) and np.all(t < 1.5 * pre)


def test_straight_command_stays_straight(desc):
    r = SimRobot(desc, _cfg(), seed=2)
    with r:
        frames = hold(r, np.zeros(desc.n_motors), 0.5)
        tip = np.array(r.truth().tip.position)
    assert math.hypot(tip[0], tip[1]) < 1e-4
    assert tip[2] == pytest.approx(desc.total_length, abs=1e-4)
    # one sample per IMU per tick, time-ordered, finite; the encoder reads zero
    assert all(len(f.imu) == desc.n_imus for f in frames)
    acc = np.array([s.acc for s in frames[-1].imu])
    assert np.allclose(np.linalg.norm(acc, axis=1), 9.81, atol=0.5)
    assert np.all(frames[-1].motor_angles == 0.0)


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0), (-0.6, 0.8)])
def test_pure_bend_goes_the_commanded_way(desc, kin, direction):
    th = 0.5
    q = np.zeros(desc.n_q)
    q[0:2] = th * np.array(direction)
    alpha = kin.motor_matrix @ q
    r = SimRobot(desc, _cfg(loads={"gravity": False}), seed=3)
    with r:
        frames = hold(r, alpha, 1.2)
        truth = r.truth()
    # the first end disk tilts toward the commanded direction by about theta
    p_end = np.array(truth.disks[4].position)
    u = np.array(direction)
    assert float(p_end[:2] @ u) > 0.9 * kin.end_frames(q)[0][0][:2] @ u
    tip_pcc = kin.tip(q)[0]
    assert np.linalg.norm(np.array(truth.tip.position) - tip_pcc) < 3e-3
    # the first IMU's accelerometer is tilted against the bend (gravity off: it reads ~0)
    # and its encoder shows the command to within one count
    lsb = 2 * math.pi / desc.motors.encoder_counts
    assert np.all(np.abs(frames[-1].motor_angles - alpha) <= lsb)


def test_bend_sign_seen_by_the_imu_under_gravity(desc, kin):
    # bending toward +x tilts the end disk's z toward +x: its accelerometer
    # (specific force, +z up at rest) reads x < 0
    q = np.zeros(desc.n_q)
    q[0] = 0.4
    r = SimRobot(desc, _cfg(), seed=4)
    with r:
        frames = hold(r, kin.motor_matrix @ q, 1.0)
    acc0 = np.mean([f.imu[0].acc for f in frames[-100:]], axis=0)
    assert acc0[0] < -9.81 * math.sin(0.3)
    assert acc0[2] > 0.0
    # and its gyro saw a rotation about +y of about the bend angle
    rate_y = np.array([f.imu[0].gyro[1] for f in frames])
    assert float(np.sum(rate_y) * 1e-3) == pytest.approx(0.4, abs=0.04)


def test_stroke_is_clamped_and_reported(desc):
    r = SimRobot(desc, _cfg(), seed=5)
    with r:
        s = desc.motors.stroke
        req = np.zeros(desc.n_motors)
        req[1] = 2 * s
        req[4] = -3 * s
        applied = r.write(MotorCommand(0.0, req))
        assert applied.angles[1] == s and applied.angles[4] == -s
        assert applied.clamped == (False, True, False, False, True, False)
        assert applied.any_clamped
        ok = r.write(MotorCommand(0.0, np.full(desc.n_motors, 0.1)))
        assert not ok.any_clamped and np.all(ok.angles == 0.1)
        assert r.motors.target.max() == pytest.approx(0.1)


def test_nan_command_is_rejected_with_a_clear_error(desc):
    r = SimRobot(desc, _cfg(), seed=6)
    with r:
        bad = np.zeros(desc.n_motors)
        bad[2] = np.nan
        t0 = r.time
        with pytest.raises(TdcrError, match=r"NaN or inf for motors \[2\]"):
            r.write(MotorCommand(0.0, bad))
        with pytest.raises(TdcrError, match="shape"):
            r.write(MotorCommand(0.0, np.zeros(desc.n_motors + 1)))
        assert r.time == t0  # nothing was applied
        r.write(MotorCommand(0.0, np.zeros(desc.n_motors)))  # still usable


def test_diverging_simulation_stops_with_a_clear_error_and_keeps_the_data(desc):
    r = SimRobot(desc, _cfg(), seed=7)
    r.connect()
    kept = hold(r, np.zeros(desc.n_motors), 0.05)
    r.data.qvel[5] = np.nan  # a diverged state
    with pytest.raises(SimulationError, match=r"diverged at t = 0\.0500 s"):
        r.write(MotorCommand(r.time, np.zeros(desc.n_motors)))
    with pytest.raises(SimulationError, match="diverged"):
        r.read()
    with pytest.raises(SimulationError, match="diverged"):
        r.write(MotorCommand(r.time, np.zeros(desc.n_motors)))
    # everything returned before is valid
    assert len(kept) == 50
    for f in kept:
        assert np.all(np.isfinite([s.gyro + s.acc for s in f.imu]))
        assert np.all(np.isfinite(f.motor_angles))
    # a fresh connect starts over
    r.connect()
    hold(r, np.zeros(desc.n_motors), 0.01)
    # NaN forces: the accelerations (and the accelerometers) go NaN within the step
    r.data.xfrc_applied[r.plant.disk_bodies[3], 0] = np.nan
    with pytest.raises(SimulationError, match=r"plant diverged at t = 0\.0100 s"):
        r.write(MotorCommand(r.time, np.zeros(desc.n_motors)))
    with pytest.raises(SimulationError, match="diverged"):
        r.truth()


def test_unstable_timestep_is_reported_not_returned(desc):
    # a far too large step with no armature and no damping blows up; the error
    # comes before any NaN leaves the plant
    cfg = _cfg(integration={"control_rate_hz": 50.0, "timestep": 0.02, "settle_time": 0.0},
               backbone={"armature": 0.0}, tendons={"damping": 0.0},
               imu={"rate_hz": 50.0})
    r = SimRobot(desc, cfg, seed=8)
    r.connect()
    with pytest.raises(SimulationError, match="diverged"):
        for _ in range(500):
            r.write(MotorCommand(r.time, np.full(desc.n_motors, 3.0)))
            f = r.read()
            assert np.all(np.isfinite([s.gyro + s.acc for s in f.imu]))


def test_payload_increases_sag(desc, kin):
    q = np.zeros(desc.n_q)
    q[0::2] = 0.5
    alpha = kin.motor_matrix @ q
    r = SimRobot(desc, _cfg(), seed=9)
    with r:
        hold(r, alpha, 1.2)
        z = [r.truth().tip.position[2]]
        for kg in (0.1, 0.3):
            r.set_payload(kg)
            assert r.payload == kg
            hold(r, alpha, 1.2)
            z.append(r.truth().tip.position[2])
        enc = r.read().motor_angles
    assert z[0] > z[1] + 5e-3 > z[2] + 10e-3
    # the motors held still: the encoders (the tendon model's input) saw nothing
    lsb = 2 * math.pi / desc.motors.encoder_counts
    assert np.all(np.abs(enc - alpha) <= lsb)
    with pytest.raises(SimulationError, match="payload"):
        r.set_payload(-1.0)


def test_push_moves_the_disk_and_it_springs_back(desc):
    r = SimRobot(desc, _cfg(), seed=10)
    with r:
        disk = 9  # the second section's end disk
        p0 = np.array(r.truth().disks[disk].position)
        r.push(disk, (0.0, 0.5, 0.0), start_s=0.1, duration_s=0.6)
        hold(r, np.zeros(desc.n_motors), 0.05)
        assert r.truth().disks[disk].position[1] == pytest.approx(p0[1], abs=1e-6)
        hold(r, np.zeros(desc.n_motors), 0.6)
        dy = r.truth().disks[disk].position[1] - p0[1]
        assert dy > 2e-3
        hold(r, np.zeros(desc.n_motors), 1.5)
        assert abs(r.truth().disks[disk].position[1] - p0[1]) < 0.2 * dy
        with pytest.raises(SimulationError, match="disk 99"):
            r.push(99, (1.0, 0.0, 0.0), 0.0, 1.0)


@pytest.mark.parametrize("mounting,acc_axis,sign", [("upright", 2, 1.0), ("hanging", 2, -1.0),
                                                    ("horizontal", 0, 1.0)])
def test_mounting_changes_gravity_direction(mounting, acc_axis, sign):
    desc = robot(2, 4, mounting)
    r = SimRobot(desc, _cfg(), seed=11)
    with r:
        frames = hold(r, np.zeros(desc.n_motors), 0.3)
        tip = np.array(r.truth().tip.position)
    acc = np.mean([f.imu[0].acc for f in frames[-50:]], axis=0)
    # the IMU reads the specific force, minus gravity, in its (nearly base-aligned) frame
    assert sign * acc[acc_axis] > 9.0
    if mounting == "horizontal":
        assert tip[0] < -1e-3  # the straight robot sags toward gravity, -x
    else:
        assert math.hypot(tip[0], tip[1]) < 1e-4


def test_frames_carry_mocap_and_exact_time(desc):
    r = SimRobot(desc, _cfg(), seed=12)
    with r:
        frames = hold(r, np.zeros(desc.n_motors), 0.1)
        truth = r.truth()
    caps = [g for f in frames for g in f.truth]
    assert len(caps) == pytest.approx(0.1 * r.cfg.mocap.rate_hz, abs=1)
    assert len(caps[-1].disks) == len(truth.disks) == 15
    assert frames[-1].t == pytest.approx(0.1) and truth.t == pytest.approx(0.1)
    ts = [s.t for f in frames for s in f.imu if s.imu == 0]
    assert np.all(np.diff(ts) > 0) and ts[0] == pytest.approx(0.0, abs=1e-4)
    assert r.true_imu_bias.shape == (3, 3)


def test_one_ms_step_matches_a_four_times_smaller_one(desc, kin):
    # the configured step is accurate: a bend settles where a 4x finer step puts it
    # (friction and backlash off: both make the rest pose depend on the path)
    q = np.array([0.8, 0.3, -0.6, 0.5, 0.7, -0.4])
    tips = []
    for dt, sub in ((0.001, 1), (0.00025, 4)):
        cfg = _cfg(tendons={"frictionloss": 0.0}, motors={"backlash": False})
        cfg = dataclasses.replace(cfg, integration=Integration(1000.0, dt, sub, 0.3))
        r = SimRobot(desc, cfg, seed=13)
        with r:
            hold(r, kin.motor_matrix @ q, 2.0)
            tips.append(np.array(r.truth().tip.position))
    assert np.linalg.norm(tips[0] - tips[1]) < 2e-5


def test_friction_makes_the_rest_pose_depend_on_the_path(desc, kin):
    # approach the same motor command from a larger and a smaller bend: with
    # friction the robot stops short on each side (hysteresis the tendon
    # model cannot see); without friction both land on the same pose
    q = np.zeros(desc.n_q)
    q[0] = 0.5
    q[2] = 0.3
    gaps = {}
    for model, f in (("elastoplastic", 1.0), ("elastoplastic", 0.0)):
        tips = []
        for scale in (1.6, 0.4):
            r = SimRobot(desc, _cfg(tendons={"frictionloss": f, "friction_model": model},
                                    motors={"backlash": False}), seed=14)
            with r:
                hold(r, kin.motor_matrix @ (scale * q), 1.0)
                hold(r, kin.motor_matrix @ q, 1.5)
                tips.append(np.array(r.truth().tip.position))
        gaps[(model, f)] = float(np.linalg.norm(tips[0] - tips[1]))
    assert gaps[("elastoplastic", 0.0)] < 2e-5
    assert gaps[("elastoplastic", 1.0)] > 1e-3


def test_drive_respects_motor_limits_backlash_and_encoder_counts(desc):
    r = SimRobot(desc, _cfg(), seed=15)
    with r:
        lim = desc.motors
        vel = []
        cmd = np.array([8.0, -8.0, 3.0, -1.0, 0.5, 0.0])
        prev_v = r.motors.velocity.copy()
        for _ in range(2500):
            r.write(MotorCommand(r.time, cmd))
            v = r.motors.velocity.copy()
            assert np.all(np.abs(v) <= lim.max_velocity + 1e-12)
            assert np.all(np.abs(v - prev_v) <= lim.max_acceleration * 1e-3 + 1e-9)
            prev_v = v
            vel.append(v)
        assert np.allclose(r.motors.shaft, cmd, atol=1e-9)  # arrived, no overshoot left
        assert np.max(np.abs(vel)) == pytest.approx(lim.max_velocity)
        # the spool lags the shaft by half the backlash after a move
        lag = r.motors.spool - r.motors.shaft
        assert np.all(np.abs(lag) <= lim.backlash / 2 + 1e-12)
        assert np.abs(lag[0]) == pytest.approx(lim.backlash / 2)
        lsb = 2 * math.pi / lim.encoder_counts
        enc = r.read().motor_angles
        assert np.allclose(enc / lsb, np.round(enc / lsb)) and np.all(np.abs(enc - cmd) <= lsb)


def test_imu_rate_must_fit_the_timestep(desc):
    cfg = _cfg(imu={"rate_hz": 300.0})
    with pytest.raises(ConfigError, match="imu.rate_hz"):
        SimRobot(desc, cfg)


def test_tendon_kernel_steps_as_mujocos_tendons(desc, kin):
    # the plant stepped without MuJoCo's tendons (their forces applied between
    # mj_step1 and mj_step2) moves as the plant with them, to rounding
    runs = []
    for native in (True, False):
        r = SimRobot(desc, _cfg(), seed=16, native_tendons=native)
        assert (r.tendons is None) == native
        with r:
            frames = []
            for k in range(400):
                q = np.array([0.9, 0.2, -0.5, 0.6, 0.7, -0.4]) * min(1.0, k / 200)
                r.write(MotorCommand(r.time, kin.motor_matrix @ q))
                frames.append(r.read())
            runs.append((np.array(r.truth().tip.position), r.tendon_tensions(),
                         np.array([s.gyro + s.acc for f in frames for s in f.imu]),
                         np.array([f.motor_angles for f in frames])))
    (tip0, ten0, imu0, enc0), (tip1, ten1, imu1, enc1) = runs
    assert np.linalg.norm(tip0 - tip1) < 1e-12
    assert np.allclose(ten0, ten1, rtol=0.0, atol=1e-8)
    assert np.array_equal(enc0, enc1)
    # IMU readings are quantized: equal but for (rare) rounding at an LSB edge
    assert np.mean(imu0 != imu1) < 1e-3
    assert np.max(np.abs(imu0 - imu1)) < 2e-2
