import copy
import math
from typing import Any

import mujoco
import numpy as np
import pytest

from estimation.kinematics import Kinematics, tendon_matrix
from hardware.description import RobotDescription, description_from_dict
from hardware.errors import ConfigError
from hardware.sim.config import SimConfig, load_sim_config, sim_config_from_dict
from hardware.sim.model import build_robot, robot_mjcf, winding_matrix
from hardware.sim.motors import TendonForces, supported

# A fixed robot for the plant tests (not config/robot.toml, which gets calibrated).
ROBOT: dict[str, Any] = {
    "robot": {"name": "test", "mounting": "upright", "tool_offset": 0.0},
    "backbone": {"rod_radius": 0.0006, "youngs_modulus": 75e9, "rod_density": 6450.0,
                 "shell_bending_stiffness": 0.015, "damping_ratio": 0.3},
    "disks": {"width": 0.064, "mid_thickness": 0.002, "mid_mass": 0.00065,
              "end_thickness": 0.0075, "end_mass": 0.0047},
    "motors": {"spool_radius": 0.01, "max_velocity": 6.0, "max_acceleration": 60.0,
               "max_jerk": 2000.0, "encoder_counts": 4096, "backlash": 0.002, "stroke": 12.0},
    "sections": [
        {"length": 0.15, "mid_disks": 4, "tendons": 4, "tendon_radius": 0.026,
         "routing_offset": off, "max_bend": mb, "actuation": "push_pull"}
        for off, mb in ((0.0, 1.4399), (0.5236, 1.5446), (1.0472, 1.5795))
    ],
}


def robot(n_sections: int = 3, tendons: int = 4, mounting: str = "upright",
          **section: Any) -> RobotDescription:
    d = copy.deepcopy(ROBOT)
    d["robot"]["mounting"] = mounting
    base = d["sections"][0]
    secs = []
    for i in range(n_sections):
        s = dict(d["sections"][i % 3])
        s.update(tendons=tendons, actuation="push_pull" if tendons % 2 == 0 else "independent")
        s.update(section)
        secs.append(s)
    d["sections"] = secs or [base]
    return description_from_dict(d, "<test robot>")


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("tendons", [3, 4])
def test_model_compiles_for_any_sections_and_tendons(n, tendons):
    desc = robot(n, tendons)
    pm = build_robot(desc, SimConfig())
    m = pm.model
    n_disks = sum(s.mid_disks + 1 for s in desc.sections)
    assert len(pm.disk_bodies) == n_disks and len(pm.end_bodies) == n
    assert m.njnt == n_disks and m.nv == 3 * n_disks  # one ball joint per disk
    assert m.ntendon == m.nu == n * tendons
    assert m.nsensordata == 6 * n
    assert pm.winding.shape == (n * tendons, desc.n_motors)
    # every tendon passes two sites on every disk up to its end disk, plus base and anchor
    for s in range(n):
        for k in range(tendons):
            t = pm.tendon_names.index(f"t{s}_{k}")
            disks = sum(sec.mid_disks + 1 for sec in desc.sections[: s + 1])
            assert m.tendon_num[t] == 2 * disks + 1
    # actuators pull only: force range [-max_tension, 0]
    assert np.all(m.actuator_forcerange[:, 1] == 0.0)
    assert np.all(m.actuator_forcerange[:, 0] < 0.0)


@pytest.mark.parametrize("tendons", [3, 4, 6])
def test_winding_matrix_reproduces_the_tendon_map(tendons):
    # alpha = M q winds each tendon by exactly the PCC length change A q.
    desc = robot(3, tendons)
    kin = Kinematics(desc)
    q = np.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.6])
    w = winding_matrix(desc)
    assert np.allclose(w @ (kin.motor_matrix @ q), tendon_matrix(desc) @ q)


def _uniform_bend(m, d, desc, q):
    """Set every ball joint to carry its share of a constant-curvature bend."""
    j = 0
    for i, sec in enumerate(desc.sections):
        ux, uy = q[2 * i], q[2 * i + 1]
        n = sec.mid_disks + 1
        w = np.array([-uy, ux, 0.0]) / n
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, w / max(np.linalg.norm(w), 1e-300),
                                  float(np.linalg.norm(w)))
        for _ in range(n):
            d.qpos[m.jnt_qposadr[j] : m.jnt_qposadr[j] + 4] = quat
            j += 1
    mujoco.mj_forward(m, d)


def test_tendon_lengths_match_a_continuously_bent_rod():
    # Across a gap of length ds bent by d, a tendon hole at offset rho toward
    # the bend travels ds sinc(d/2) - 2 rho sin(d/2) on a continuous rod; the
    # chain model matches that to O(d^4).
    desc = robot(3, 4)
    pm = build_robot(desc, SimConfig())
    m = pm.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    l0 = d.ten_length.copy()
    q = np.array([0.9, 0.4, -0.7, 0.8, 1.0, -0.5])
    _uniform_bend(m, d, desc, q)
    dl = d.ten_length - l0
    expected = []
    for s, sec in enumerate(desc.sections):
        for sig in sec.tendon_angles:
            total = 0.0
            for i in range(s + 1):
                sj = desc.sections[i]
                n = sj.mid_disks + 1
                ds = sj.length / n
                th = math.hypot(q[2 * i], q[2 * i + 1]) / n
                phi = math.atan2(q[2 * i + 1], q[2 * i])
                rho = sec.tendon_radius * math.cos(sig - phi)
                total += n * (ds * math.sin(th / 2) / (th / 2) - 2 * rho * math.sin(th / 2) - ds)
            expected.append(total)
    assert np.max(np.abs(dl - np.array(expected))) < 2e-6
    # and it differs from the linear PCC map only by the small second-order terms
    assert np.max(np.abs(dl - tendon_matrix(desc) @ q)) < 2e-3


def test_uniform_bend_puts_disks_near_the_pcc_arc():
    desc = robot(3, 4)
    pm = build_robot(desc, SimConfig())
    m = pm.model
    d = mujoco.MjData(m)
    q = np.array([0.6, 0.2, -0.5, 0.4, 0.7, -0.3])
    _uniform_bend(m, d, desc, q)
    kin = Kinematics(desc)
    p_pcc, r_pcc = kin.disk_frames(q)
    p_sim = d.xpos[list(pm.disk_bodies)]
    r_sim = d.xmat[list(pm.disk_bodies)].reshape(-1, 3, 3)
    # orientations are exact; positions sit on slightly short chords
    assert np.allclose(r_sim, r_pcc, atol=1e-9)
    err = np.linalg.norm(p_sim - p_pcc, axis=1)
    assert err.max() < 2e-3 and err.max() > 1e-5


def test_imu_sites_are_rotated_by_the_mounting_misalignment():
    desc = robot(2, 4)
    cfg = SimConfig()
    mis = ((0.02, -0.01, 0.03), (0.0, 0.04, 0.0)) + ((0.0, 0.0, 0.0),) * 3
    cfg = sim_config_from_dict({"imu_mounting": {"imu0": list(mis[0]), "imu1": list(mis[1])},
                                "loads": {"gravity": True}})
    pm = build_robot(desc, cfg)
    m = pm.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for i, site in enumerate(pm.imu_sites):
        r = d.site_xmat[site].reshape(3, 3)
        rv = np.array(mis[i])
        expected = np.zeros(9)
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, rv / np.linalg.norm(rv), float(np.linalg.norm(rv)))
        mujoco.mju_quat2Mat(expected, quat)
        assert np.allclose(r, expected.reshape(3, 3), atol=1e-9)
        acc = d.sensordata[pm.acc_adr + 3 * i : pm.acc_adr + 3 * i + 3]
        assert np.allclose(acc, r.T @ np.array([0.0, 0.0, 9.81]), atol=1e-9)
    assert cfg.imu_mounting.misalignment[:2] == mis[:2]


def test_rest_lengths_give_the_pretension_and_damping_is_set():
    desc = robot(3, 4)
    cfg = SimConfig()
    pm = build_robot(desc, cfg)
    m = pm.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    k, sig = pm.tendon_stiffness, pm.stick_stiffness
    # the actuator is the cable (k) plus the friction stick element (sigma)
    assert np.allclose(m.actuator_gainprm[:, 0], k + sig) and np.all(sig > 0.0)
    d.ctrl[:] = (k * pm.rest_ctrl + sig * d.ten_length) / (k + sig)
    mujoco.mj_forward(m, d)
    assert np.allclose(-d.actuator_force, cfg.tendons.pretension)
    # stiffness EA / free length, distal tendons longer hence softer
    free = [0.15 * (s + 1) + cfg.tendons.lead_length for s in range(3) for _ in range(4)]
    assert np.allclose(k, cfg.tendons.axial_stiffness / np.array(free))
    assert np.all(m.dof_damping > 0.0) and pm.first_mode > 0.0
    # MuJoCo's own frictionloss instead: no stick element, frictionloss on the tendons
    alt = sim_config_from_dict({"tendons": {"friction_model": "frictionloss"}})
    pm2 = build_robot(desc, alt)
    assert np.all(pm2.stick_stiffness == 0.0)
    assert np.allclose(pm2.model.tendon_frictionloss, alt.tendons.frictionloss)
    assert np.all(pm.model.tendon_frictionloss == 0.0)


def test_gravity_follows_the_mounting_and_can_be_switched_off():
    for mounting, g in (("upright", (0, 0, -9.81)), ("hanging", (0, 0, 9.81)),
                        ("horizontal", (-9.81, 0, 0))):
        xml, _ = robot_mjcf(robot(1, 4, mounting), SimConfig())
        m = mujoco.MjModel.from_xml_string(xml)
        assert np.allclose(m.opt.gravity, g)
    cfg = sim_config_from_dict({"loads": {"gravity": False}})
    m = build_robot(robot(1, 4), cfg).model
    assert np.allclose(m.opt.gravity, 0.0)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_shipped_sim_config_loads_and_is_strict():
    cfg = load_sim_config()
    assert cfg.integration.timestep * cfg.integration.substeps == pytest.approx(
        1.0 / cfg.integration.control_rate_hz)
    with pytest.raises(ConfigError, match="tendons.colour"):
        sim_config_from_dict({"tendons": {"colour": "red"}}, "sim.toml")
    with pytest.raises(ConfigError, match="integration.substeps"):
        sim_config_from_dict({"integration": {"timestep": 0.001, "substeps": 2}}, "sim.toml")
    with pytest.raises(ConfigError, match="tendons.pretension"):
        sim_config_from_dict({"tendons": {"pretension": 200.0}}, "sim.toml")
    with pytest.raises(ConfigError, match="imu.gyro_noise_density"):
        sim_config_from_dict({"imu": {"gyro_noise_density": -1.0}}, "sim.toml")
    with pytest.raises(ConfigError, match="mocap.rate_hz"):
        sim_config_from_dict({"mocap": {"rate_hz": 0.0}}, "sim.toml")
    with pytest.raises(ConfigError, match="imu_mounting.imu2"):
        sim_config_from_dict({"imu_mounting": {"imu2": [1.0, 0.0, 0.0]}}, "sim.toml")


@pytest.mark.parametrize("n, tendons", [(3, 4), (2, 3)])
def test_tendon_kernel_reproduces_mujocos_tendons(n, tendons):
    # the same lengths, forces (slack and saturated ones included) and
    # generalised forces as MuJoCo's spatial tendons, at random bent poses
    pm = build_robot(robot(n, tendons), SimConfig())
    m, bare = pm.model, pm.bare_model
    assert bare is not None and supported(m) and bare.ntendon == bare.nu == 0
    assert np.array_equal(bare.dof_damping, m.dof_damping)
    d, db = mujoco.MjData(m), mujoco.MjData(bare)
    ctrl = np.zeros(m.nu)
    tf = TendonForces(m, pm.tendon_paths, db.site_xpos, db.xmat, db.xanchor, ctrl,
                      db.qfrc_applied, native=False)  # the VM: no compiler needed here
    rng = np.random.default_rng(3)
    slack = saturated = 0
    for _ in range(5):
        for j in range(m.njnt):
            w = rng.normal(size=3) * 0.15
            q = np.zeros(4)
            mujoco.mju_axisAngle2Quat(q, w / np.linalg.norm(w), float(np.linalg.norm(w)))
            d.qpos[4 * j : 4 * j + 4] = q
        d.ctrl[:] = pm.rest_ctrl + rng.normal(size=m.nu) * 2e-3
        mujoco.mj_forward(m, d)
        db.qpos[:] = d.qpos
        ctrl[:] = d.ctrl
        mujoco.mj_forward(bare, db)
        tf.evaluate()
        assert np.allclose(tf.length, d.ten_length, rtol=0.0, atol=1e-14)
        assert np.allclose(tf.force, d.actuator_force, rtol=0.0, atol=1e-9)
        assert np.allclose(db.qfrc_applied, d.qfrc_actuator, rtol=0.0, atol=1e-11)
        slack += int(np.sum(d.actuator_force == 0.0))
        saturated += int(np.sum(d.actuator_force == m.actuator_forcerange[:, 0]))
    assert slack > 0 and saturated > 0


def test_tendon_kernel_only_where_exact():
    desc = robot(3, 4)
    assert not supported(build_robot(desc, sim_config_from_dict(
        {"tendons": {"friction_model": "frictionloss"}})).model)
    assert not supported(build_robot(desc, sim_config_from_dict(
        {"tendons": {"damping": 5.0}})).model)
    assert supported(build_robot(desc, sim_config_from_dict(
        {"tendons": {"friction_model": "frictionloss", "frictionloss": 0.0}})).model)
