"""The simulated plant's own settings, from ``config/sim.toml``.

Everything the MuJoCo plant needs beyond the robot description
(``config/robot.toml``): integration, plant-only material values (tendon
stiffness, friction, armature), the motor servo, loads, how each IMU sits on
its end disk, and the IMU error and motion-capture tables. The ``[imu]`` and
``[mocap]`` tables are parsed by :mod:`hardware.sim.imu_model` and
:mod:`hardware.sim.mocap`. Every table is read strictly: unknown keys and
out-of-range values raise :class:`~hardware.errors.ConfigError` naming the
file, the key, the value and the allowed range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hardware.schema import Table, load_toml
from hardware.sim.imu_model import ImuErrorParams, imu_params_from_table
from hardware.sim.mocap import MocapParams, mocap_params_from_table

#: The plant configuration shipped with tdcr.
DEFAULT_SIM = Path(__file__).resolve().parents[2] / "config" / "sim.toml"

#: How tendon friction is computed (see :class:`TendonSim`).
FRICTION_MODELS = ("elastoplastic", "frictionloss")

#: IMU mounting keys, one per possible section (the description allows 1 to 5).
MAX_IMUS = 5


@dataclass(frozen=True)
class Integration:
    """Time stepping.

    Attributes:
        control_rate_hz: Control rate; one ``Robot.write`` advances 1 / rate [Hz].
        timestep: MuJoCo step (implicitfast) [s].
        substeps: Physics steps per control tick [-]; ``timestep * substeps``
            equals the control period.
        settle_time: Simulated at ``connect()`` with the motors at zero, before
            the clock is set to 0 [s].
    """

    control_rate_hz: float = 1000.0
    timestep: float = 0.001
    substeps: int = 1
    settle_time: float = 0.3

    @property
    def control_period(self) -> float:
        """Control period [s]."""
        return 1.0 / self.control_rate_hz


@dataclass(frozen=True)
class BackboneSim:
    """Plant-only backbone values (materials are in robot.toml).

    Attributes:
        armature: Rotor inertia added to every ball joint [kg m^2]. It lowers
            the highest (local, tendon-stiffened) modes below the 1 ms
            stability limit; it has no effect on statics.
        joint_frictionloss: Dry friction in every joint, shell hysteresis [N m].
    """

    armature: float = 3.0e-5
    joint_frictionloss: float = 0.0


@dataclass(frozen=True)
class TendonSim:
    """The tendons (cables) and their drive.

    Attributes:
        axial_stiffness: EA of a tendon [N]; a tendon of free length l from
            spool to anchor has stiffness EA / l [N/m].
        lead_length: Free tendon between the base plate and the spool [m].
        pretension: Tension of every tendon at the straight pose with all
            motors at zero [N].
        max_tension: Largest tension a motor can hold (stall torque / spool
            radius) [N].
        frictionloss: Dry friction of each tendon in the disk holes: the most
            friction can add to or take from its tension [N].
        friction_model: ``elastoplastic`` (default): a stick-slip (Dahl-type)
            element per tendon (see :mod:`hardware.sim.motors`), with stick
            stiffness equal to the tendon's own; or ``frictionloss``: MuJoCo's
            tendon frictionloss. The latter is a soft constraint: held under a
            load below the friction it creeps back to the frictionless pose
            (a motor command approached from above and from below settles
            0.3 um apart after 1.5 s, against 1.7 mm with the elasto-plastic
            element), and it costs about 50 us per step while the robot
            moves, half the 1 kHz budget.
        damping: Cable damping while taut [N s/m].
    """

    axial_stiffness: float = 5000.0
    lead_length: float = 0.05
    pretension: float = 20.0
    max_tension: float = 100.0
    frictionloss: float = 1.0
    friction_model: str = "elastoplastic"
    damping: float = 0.0


@dataclass(frozen=True)
class MotorSim:
    """The motor model (limits, backlash and encoder resolution are in robot.toml).

    Attributes:
        servo_bandwidth: Gain of the position loop, velocity per unit error [1/s].
        backlash: Whether the gear backlash of robot.toml is modelled.
        quantize_encoder: Whether encoder angles are rounded to whole counts.
    """

    servo_bandwidth: float = 80.0
    backlash: bool = True
    quantize_encoder: bool = True


@dataclass(frozen=True)
class Loads:
    """Gravity and the tip payload.

    Attributes:
        gravity: Whether gravity acts (direction from the robot's mounting).
        payload: Tip payload at start [kg]; ``SimRobot.set_payload`` changes it.
        payload_offset: Payload centre beyond the tip point along the tip z
            axis [m].
        payload_radius: Radius of the payload, a solid sphere, for its
            inertia [m].
    """

    gravity: bool = True
    payload: float = 0.0
    payload_offset: float = 0.0
    payload_radius: float = 0.02


@dataclass(frozen=True)
class ImuMounting:
    """How each IMU sits on its end disk.

    Attributes:
        misalignment: Per IMU (index 0 at the base), the rotation vector of
            the IMU frame relative to its end disk [rad].
    """

    misalignment: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),) * MAX_IMUS


@dataclass(frozen=True)
class SimConfig:
    """The whole plant configuration.

    Attributes:
        integration: Time stepping.
        backbone: Plant-only backbone values.
        tendons: Tendons and their drive.
        motors: Motor model.
        loads: Gravity and payload.
        imu_mounting: IMU mounting rotations.
        imu: IMU error model parameters.
        mocap: Motion-capture parameters.
        source: File the configuration came from.
    """

    integration: Integration = field(default_factory=Integration)
    backbone: BackboneSim = field(default_factory=BackboneSim)
    tendons: TendonSim = field(default_factory=TendonSim)
    motors: MotorSim = field(default_factory=MotorSim)
    loads: Loads = field(default_factory=Loads)
    imu_mounting: ImuMounting = field(default_factory=ImuMounting)
    imu: ImuErrorParams = field(default_factory=ImuErrorParams)
    mocap: MocapParams = field(default_factory=MocapParams)
    source: str = "<defaults>"


def load_sim_config(path: str | Path = DEFAULT_SIM) -> SimConfig:
    """Load and validate a plant configuration.

    Args:
        path: TOML file, by default the shipped ``config/sim.toml``.

    Returns:
        The validated configuration.

    Raises:
        ConfigError: Naming file, key, value and what is allowed.
    """
    return sim_config_from_dict(load_toml(path), str(path))


def sim_config_from_dict(data: dict[str, Any], source: str = "<memory>") -> SimConfig:
    """Validate a parsed sim table (see :func:`load_sim_config`)."""
    root = Table(data, source)

    t = root.sub("integration")
    d_int = Integration()
    rate = t.number("control_rate_hz", d_int.control_rate_hz, lo=1.0, hi=1e5)
    dt = t.number("timestep", d_int.timestep, lo=1e-6, hi=0.1)
    sub = t.integer("substeps", d_int.substeps, lo=1, hi=1000)
    settle = t.number("settle_time", d_int.settle_time, lo=0.0, hi=60.0)
    if not math.isclose(dt * sub, 1.0 / rate, rel_tol=1e-9):
        raise t.error("substeps", sub,
                      f"timestep * substeps = 1 / control_rate_hz = {1.0 / rate:g} s "
                      f"(timestep = {dt:g} s)")
    t.finish()
    integration = Integration(rate, dt, sub, settle)

    t = root.sub("backbone")
    d_bb = BackboneSim()
    backbone = BackboneSim(
        armature=t.number("armature", d_bb.armature, lo=0.0, hi=1.0),
        joint_frictionloss=t.number("joint_frictionloss", d_bb.joint_frictionloss,
                                    lo=0.0, hi=10.0),
    )
    t.finish()

    t = root.sub("tendons")
    d_t = TendonSim()
    tendons = TendonSim(
        axial_stiffness=t.number("axial_stiffness", d_t.axial_stiffness, lo=1.0, hi=1e8),
        lead_length=t.number("lead_length", d_t.lead_length, lo=0.0, hi=10.0),
        pretension=t.number("pretension", d_t.pretension, lo=0.0, hi=1e4),
        max_tension=t.number("max_tension", d_t.max_tension, lo=0.0, hi=1e5, lo_open=True),
        frictionloss=t.number("frictionloss", d_t.frictionloss, lo=0.0, hi=1e3),
        friction_model=t.string("friction_model", d_t.friction_model,
                                choices=FRICTION_MODELS),
        damping=t.number("damping", d_t.damping, lo=0.0, hi=1e5),
    )
    if tendons.pretension >= tendons.max_tension:
        raise t.error("pretension", tendons.pretension,
                      f"below max_tension = {tendons.max_tension:g} N")
    t.finish()

    t = root.sub("motors")
    d_m = MotorSim()
    motors = MotorSim(
        servo_bandwidth=t.number("servo_bandwidth", d_m.servo_bandwidth, lo=0.0, hi=1e5,
                                 lo_open=True),
        backlash=t.boolean("backlash", d_m.backlash),
        quantize_encoder=t.boolean("quantize_encoder", d_m.quantize_encoder),
    )
    t.finish()

    t = root.sub("loads")
    d_l = Loads()
    loads = Loads(
        gravity=t.boolean("gravity", d_l.gravity),
        payload=t.number("payload", d_l.payload, lo=0.0, hi=100.0),
        payload_offset=t.number("payload_offset", d_l.payload_offset, lo=0.0, hi=1.0),
        payload_radius=t.number("payload_radius", d_l.payload_radius, lo=0.0, hi=1.0,
                                lo_open=True),
    )
    t.finish()

    t = root.sub("imu_mounting")
    mis = []
    for i in range(MAX_IMUS):
        v = t.vector(f"imu{i}", 3, (0.0, 0.0, 0.0))
        if math.sqrt(sum(x * x for x in v)) > 0.5:
            raise t.error(f"imu{i}", list(v), "a rotation vector of norm <= 0.5 rad")
        mis.append((v[0], v[1], v[2]))
    t.finish()

    imu = imu_params_from_table(root.sub("imu"))
    mocap = mocap_params_from_table(root.sub("mocap"))
    root.finish()
    return SimConfig(integration, backbone, tendons, motors, loads,
                     ImuMounting(tuple(mis)), imu, mocap, source)
