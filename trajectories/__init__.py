"""References as functions of time: tip position/velocity, tip roll/pitch, or q.

See :class:`~trajectories.base.Reference`; build one from TOML with
:func:`~trajectories.config.reference_from_table`.
"""

from trajectories.attitude import AttitudeSegment, AttitudeSequence, durability_sequence
from trajectories.base import (
    KINDS,
    Approach,
    Kind,
    Plane,
    Reference,
    ReferenceSample,
    TrajectoryError,
    path_length,
    with_approach,
)
from trajectories.config import TYPES, reference_from_table
from trajectories.curves import Circle, FigureEight, Spiral
from trajectories.spark import Spark
from trajectories.static import StaticPoses, hold_pose, planar_shapes
from trajectories.waypoints import Waypoints

__all__ = [
    "KINDS",
    "TYPES",
    "Approach",
    "AttitudeSegment",
    "AttitudeSequence",
    "Circle",
    "FigureEight",
    "Kind",
    "Plane",
    "Reference",
    "ReferenceSample",
    "Spark",
    "Spiral",
    "StaticPoses",
    "TrajectoryError",
    "Waypoints",
    "durability_sequence",
    "hold_pose",
    "path_length",
    "planar_shapes",
    "reference_from_table",
    "with_approach",
]
