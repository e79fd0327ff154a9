"""The robot description: geometry, materials and motors, from ``config/robot.toml``.

Everything is in SI units. The description is pure data (frozen dataclasses);
kinematics live in :mod:`estimation.kinematics`, the plant in :mod:`hardware.sim`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from hardware.schema import Table, load_toml

#: The reference robot shipped with tdcr.
DEFAULT_ROBOT = Path(__file__).resolve().parent.parent / "config" / "robot.toml"

MOUNTINGS = ("upright", "hanging", "horizontal")
ACTUATIONS = ("push_pull", "independent")
GRAVITY = 9.81  # [m/s^2]


@dataclass(frozen=True)
class Section:
    """One constant-curvature section.

    Attributes:
        length: Arc length [m].
        mid_disks: Number of spacer disks between the section's ends [-].
        tendons: Number of tendons that terminate at this section's end disk [-].
        tendon_radius: Distance of the tendon holes from the backbone [m].
        routing_offset: Angle of the first tendon about the backbone [rad].
        max_bend: Largest bending angle theta [rad].
        actuation: ``push_pull`` (motor k drives tendons k and k + n/2) or
            ``independent`` (one motor per tendon).
    """

    length: float
    mid_disks: int
    tendons: int
    tendon_radius: float
    routing_offset: float
    max_bend: float
    actuation: str

    @property
    def tendon_angles(self) -> tuple[float, ...]:
        """Angles sigma_k of this section's tendons [rad]."""
        return tuple(
            self.routing_offset + 2.0 * math.pi * k / self.tendons for k in range(self.tendons)
        )

    @property
    def motors(self) -> int:
        """Number of motors driving this section [-]."""
        return self.tendons // 2 if self.actuation == "push_pull" else self.tendons

    @property
    def disk_fractions(self) -> tuple[float, ...]:
        """Arc-length fractions of the section's disks, the end disk last [-]."""
        n = self.mid_disks + 1
        return tuple((j + 1) / n for j in range(n))


@dataclass(frozen=True)
class Backbone:
    """The elastic backbone: a Ni-Ti rod inside an origami shell.

    Attributes:
        rod_radius: Rod radius [m].
        youngs_modulus: Rod Young's modulus [Pa].
        rod_density: Rod density [kg/m^3].
        shell_bending_stiffness: Bending stiffness EI added by the shell [N m^2].
        damping_ratio: Damping ratio of the first bending mode [-].
    """

    rod_radius: float
    youngs_modulus: float
    rod_density: float
    shell_bending_stiffness: float
    damping_ratio: float

    @property
    def rod_bending_stiffness(self) -> float:
        """EI of the rod alone [N m^2]."""
        return self.youngs_modulus * math.pi * self.rod_radius**4 / 4.0

    @property
    def bending_stiffness(self) -> float:
        """Total EI, rod plus shell [N m^2]."""
        return self.rod_bending_stiffness + self.shell_bending_stiffness


@dataclass(frozen=True)
class Disks:
    """Disk geometry and masses.

    Attributes:
        width: Side of the square disks [m].
        mid_thickness: Spacer disk thickness [m].
        mid_mass: Spacer disk mass [kg].
        end_thickness: End disk thickness [m].
        end_mass: End disk mass, IMU included [kg].
    """

    width: float
    mid_thickness: float
    mid_mass: float
    end_thickness: float
    end_mass: float


@dataclass(frozen=True)
class Motors:
    """Tendon motors (all alike).

    Attributes:
        spool_radius: Spool radius rho [m].
        max_velocity: Velocity limit [rad/s].
        max_acceleration: Acceleration limit [rad/s^2].
        max_jerk: Jerk limit [rad/s^3].
        encoder_counts: Encoder resolution [counts/rev].
        backlash: Gear backlash [rad].
        stroke: Each motor stays within +-stroke of its straight-pose zero [rad].
    """

    spool_radius: float
    max_velocity: float
    max_acceleration: float
    max_jerk: float
    encoder_counts: int
    backlash: float
    stroke: float


@dataclass(frozen=True)
class Tendons:
    """The tendons' elasticity, as the controller models it (all tendons alike).

    The controller's actuation map uses these to wind the extra length an
    elastic tendon stretches under the tension that holds a bend (see
    ``estimation.kinematics.actuation_matrix``). The simulated plant has its
    own, true values in ``config/sim.toml``; the shipped defaults agree.

    Attributes:
        axial_stiffness: EA of one tendon [N]; ``inf`` models inextensible
            tendons (the purely geometric map).
        lead_length: Free tendon between the base plate and the spool [m].
        pretension: Tension of every tendon in the straight pose [N].
        min_tension: Least tension the controller keeps on every tendon
            (taut, with a margin) [N].
        max_tension: Most tension a motor holds (stall torque / spool radius) [N].
        friction: Most force the disk holes' friction adds to or takes from a
            sliding tendon's tension [N] (the controller winds against it).
    """

    axial_stiffness: float
    lead_length: float
    pretension: float
    min_tension: float = 0.0
    max_tension: float = math.inf
    friction: float = 0.0

    @property
    def rigid(self) -> bool:
        """Whether the tendons are modelled inextensible."""
        return math.isinf(self.axial_stiffness)


#: Inextensible tendons: the geometric motor map.
RIGID_TENDONS = Tendons(math.inf, 0.0, 0.0)


@dataclass(frozen=True)
class RobotDescription:
    """The whole robot.

    Attributes:
        name: Robot name.
        mounting: ``upright`` (base z up), ``hanging`` (base z down) or
            ``horizontal`` (base z along world x).
        tool_offset: Tip point beyond the last end disk along its z axis [m].
        backbone: Backbone materials.
        disks: Disk geometry.
        motors: Motor limits.
        sections: Sections from base to tip.
        source: File the description came from.
        tendons: Tendon elasticity (default inextensible).
    """

    name: str
    mounting: str
    tool_offset: float
    backbone: Backbone
    disks: Disks
    motors: Motors
    sections: tuple[Section, ...]
    source: str = "<memory>"
    tendons: Tendons = RIGID_TENDONS

    @property
    def n_sections(self) -> int:
        """Number of sections [-]."""
        return len(self.sections)

    @property
    def n_q(self) -> int:
        """Number of configuration entries, 2 per section [-]."""
        return 2 * len(self.sections)

    @property
    def n_motors(self) -> int:
        """Total number of motors [-]."""
        return sum(s.motors for s in self.sections)

    @property
    def n_imus(self) -> int:
        """One IMU per section end disk [-]."""
        return len(self.sections)

    @property
    def total_length(self) -> float:
        """Backbone length [m]."""
        return sum(s.length for s in self.sections)

    @property
    def gravity_in_base(self) -> tuple[float, float, float]:
        """Gravity vector expressed in the base frame [m/s^2]."""
        return {
            "upright": (0.0, 0.0, -GRAVITY),
            "hanging": (0.0, 0.0, GRAVITY),
            "horizontal": (-GRAVITY, 0.0, 0.0),
        }[self.mounting]


def load_description(path: str | Path = DEFAULT_ROBOT) -> RobotDescription:
    """Load and validate a robot description.

    Args:
        path: TOML file, by default the shipped reference robot.

    Returns:
        The validated description.

    Raises:
        ConfigError: Naming file, key, value and what is allowed, for any bad or
            unknown key.
    """
    src = str(path)
    return description_from_dict(load_toml(path), src)


def description_from_dict(data: dict, source: str = "<memory>") -> RobotDescription:
    """Validate a parsed robot table (see :func:`load_description`)."""
    root = Table(data, source)
    r = root.sub("robot", required=True)
    name = r.string("name")
    mounting = r.string("mounting", "upright", choices=MOUNTINGS)
    tool = r.number("tool_offset", 0.0, lo=0.0, hi=1.0)
    r.finish()

    b = root.sub("backbone", required=True)
    backbone = Backbone(
        rod_radius=b.number("rod_radius", lo=0.0, hi=0.05, lo_open=True),
        youngs_modulus=b.number("youngs_modulus", lo=1e5, hi=1e12),
        rod_density=b.number("rod_density", lo=1.0, hi=30000.0),
        shell_bending_stiffness=b.number("shell_bending_stiffness", 0.0, lo=0.0, hi=100.0),
        damping_ratio=b.number("damping_ratio", 0.3, lo=0.0, hi=10.0),
    )
    b.finish()

    d = root.sub("disks", required=True)
    disks = Disks(
        width=d.number("width", lo=0.0, hi=1.0, lo_open=True),
        mid_thickness=d.number("mid_thickness", lo=0.0, hi=0.1, lo_open=True),
        mid_mass=d.number("mid_mass", lo=0.0, hi=10.0, lo_open=True),
        end_thickness=d.number("end_thickness", lo=0.0, hi=0.1, lo_open=True),
        end_mass=d.number("end_mass", lo=0.0, hi=10.0, lo_open=True),
    )
    d.finish()

    m = root.sub("motors", required=True)
    motors = Motors(
        spool_radius=m.number("spool_radius", lo=0.0, hi=1.0, lo_open=True),
        max_velocity=m.number("max_velocity", lo=0.0, hi=1e4, lo_open=True),
        max_acceleration=m.number("max_acceleration", lo=0.0, hi=1e6, lo_open=True),
        max_jerk=m.number("max_jerk", lo=0.0, hi=1e8, lo_open=True),
        encoder_counts=m.integer("encoder_counts", 4096, lo=2, hi=2**31 - 1),
        backlash=m.number("backlash", 0.0, lo=0.0, hi=1.0),
        stroke=m.number("stroke", lo=0.0, hi=1e4, lo_open=True),
    )
    m.finish()

    t = root.sub("tendons")
    ea = t.number("axial_stiffness", 0.0, lo=0.0, hi=1e9)  # 0: not given, inextensible
    ea = math.inf if ea == 0.0 else ea
    pre = t.number("pretension", 0.0, lo=0.0, hi=1e4)
    t_max = t.number("max_tension", 0.0, lo=0.0, hi=1e5)  # 0: not given, unbounded
    tendon_props = Tendons(
        axial_stiffness=ea,
        lead_length=t.number("lead_length", 0.0, lo=0.0, hi=10.0),
        pretension=pre,
        min_tension=t.number("min_tension", 0.0, lo=0.0, hi=pre),
        max_tension=math.inf if t_max == 0.0 else t_max,
        friction=t.number("friction", 0.0, lo=0.0, hi=1e3),
    )
    if tendon_props.max_tension <= pre:
        raise t.error("max_tension", t_max, f"more than the pretension ({pre} N)")
    t.finish()

    secs = root.tables("sections")
    if not 1 <= len(secs) <= 5:
        raise root.error("sections", f"{len(secs)} sections", "1 to 5 [[sections]] tables")
    sections = []
    for s in secs:
        tendons = s.integer("tendons", lo=3, hi=16)
        actuation = s.string("actuation", "push_pull", choices=ACTUATIONS)
        if actuation == "push_pull" and tendons % 2:
            raise s.error("tendons", tendons, "an even number with actuation = 'push_pull'")
        sections.append(
            Section(
                length=s.number("length", lo=0.0, hi=5.0, lo_open=True),
                mid_disks=s.integer("mid_disks", lo=0, hi=50),
                tendons=tendons,
                tendon_radius=s.number("tendon_radius", lo=0.0, hi=0.5, lo_open=True),
                routing_offset=s.number("routing_offset", 0.0, lo=-2 * math.pi, hi=2 * math.pi),
                max_bend=s.number("max_bend", lo=0.0, hi=math.pi, lo_open=True),
                actuation=actuation,
            )
        )
        s.finish()
    root.finish()
    return RobotDescription(
        name=name,
        mounting=mounting,
        tool_offset=tool,
        backbone=backbone,
        disks=disks,
        motors=motors,
        sections=tuple(sections),
        source=source,
        tendons=tendon_props,
    )
