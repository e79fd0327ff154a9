"""The reachable workspace of a robot from its bend limits (paper Fig. 4, Eq. 18).

Every section's bending angle theta_i is sampled in [0, max_bend_i] and the
tip follows from the PCC forward kinematics (:class:`Kinematics`, evaluated
for many samples at once through ``f_tip.map``). Two sample sets:

- the Y-Z slice: every section bends in the Y-Z plane (phi_i = +-pi/2, i.e.
  u_i = (0, s_i) with s_i in [-max_bend_i, max_bend_i]). PCC with no torsion
  makes the workspace axisymmetric about the base z axis, so this planar
  family draws its cross-section, as in the paper's Fig. 4. Besides the
  quasi-random samples, the slice holds every corner of the box
  {-max_bend_i, 0, +max_bend_i}, so the straight pose and the fully bent
  shapes are always in.
- the 3-D cloud: theta_i uniform in [0, max_bend_i] and phi_i uniform in
  [-pi, pi), each section independently.

The figures (reach from the base, lateral reach, lowest and highest tip)
are taken over both sets. Heights are along the base z axis (up for an
upright robot), in the base frame.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.stats import qmc

from estimation.kinematics import Kinematics
from hardware.description import RobotDescription
from hardware.errors import ConfigError

Array = NDArray[np.float64]

#: Allowed sample counts per set [-].
MIN_SAMPLES = 100
MAX_SAMPLES = 1_000_000
#: Samples per mapped FK call (bounds the temporary arrays) [-].
_CHUNK = 65_536


@dataclass(frozen=True)
class Workspace:
    """The sampled workspace of one robot.

    Attributes:
        robot: Robot name.
        plane_q: Configurations of the Y-Z slice (N, 2n) [rad].
        plane_tips: Their tip positions (N, 3) [m]; x is 0.
        cloud_q: Configurations of the 3-D cloud (M, 2n) [rad].
        cloud_tips: Their tip positions (M, 3) [m].
        reach: Largest tip distance from the base [m].
        lateral_reach: Largest tip distance from the base z axis [m].
        min_height: Lowest tip along the base z axis [m].
        max_height: Highest tip along the base z axis [m].
    """

    robot: str
    plane_q: Array
    plane_tips: Array
    cloud_q: Array
    cloud_tips: Array
    reach: float
    lateral_reach: float
    min_height: float
    max_height: float

    @property
    def samples(self) -> int:
        """Configurations evaluated, both sets [-]."""
        return int(len(self.plane_q) + len(self.cloud_q))

    def figures(self) -> dict[str, float | int | str]:
        """The headline figures in millimetres, as printed and written to JSON."""
        return {
            "robot": self.robot,
            "reach_mm": round(1e3 * self.reach, 3),
            "lateral_reach_mm": round(1e3 * self.lateral_reach, 3),
            "min_tip_height_mm": round(1e3 * self.min_height, 3),
            "max_tip_height_mm": round(1e3 * self.max_height, 3),
            "samples": self.samples,
            "plane_samples": int(len(self.plane_q)),
            "cloud_samples": int(len(self.cloud_q)),
        }


def check_samples(samples: int) -> int:
    """``samples`` if it is an allowed count, else ConfigError."""
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or not (
            MIN_SAMPLES <= samples <= MAX_SAMPLES):
        raise ConfigError("--samples", "samples", samples,
                          f"an integer from {MIN_SAMPLES} to {MAX_SAMPLES}")
    return int(samples)


def plane_configurations(desc: RobotDescription, samples: int, seed: int = 0) -> Array:
    """Y-Z slice configurations: u_i = (0, s_i), s_i in [-max_bend_i, max_bend_i].

    Args:
        desc: The robot.
        samples: Quasi-random samples (scrambled Halton) [-].
        seed: Scrambling seed.

    Returns:
        (samples + 3^n, 2n) configurations [rad], the box corners last.
    """
    n = desc.n_sections
    lim = np.array([s.max_bend for s in desc.sections])
    unit = qmc.Halton(d=n, scramble=True, seed=seed).random(samples)
    corners = np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=n)))
    s = np.vstack([(2.0 * unit - 1.0) * lim, corners * lim])
    q = np.zeros((len(s), 2 * n))
    q[:, 1::2] = s
    return q


def cloud_configurations(desc: RobotDescription, samples: int, seed: int = 0) -> Array:
    """3-D configurations: theta_i uniform in [0, max_bend_i], phi_i in [-pi, pi).

    Args:
        desc: The robot.
        samples: Quasi-random samples (scrambled Halton) [-].
        seed: Scrambling seed.

    Returns:
        (samples, 2n) configurations [rad].
    """
    n = desc.n_sections
    lim = np.array([s.max_bend for s in desc.sections])
    unit = qmc.Halton(d=2 * n, scramble=True, seed=seed + 1).random(samples)
    theta = unit[:, :n] * lim
    phi = (2.0 * unit[:, n:] - 1.0) * math.pi
    q = np.empty((samples, 2 * n))
    q[:, 0::2] = theta * np.cos(phi)
    q[:, 1::2] = theta * np.sin(phi)
    return q


def tip_positions(kin: Kinematics, q: Array) -> Array:
    """Tip positions (N, 3) [m] of configurations (N, 2n), by mapped FK calls."""
    q = np.asarray(q, dtype=float)
    n = len(q)
    if n == 0:
        return np.zeros((0, 3))
    chunk = min(n, _CHUNK)
    fmap = kin.f_tip.map(chunk)
    out = np.empty((n, 3))
    for a in range(0, n, chunk):
        part = q[a : a + chunk]
        m = len(part)
        if m < chunk:  # pad the last chunk to the mapped size
            part = np.vstack([part, np.zeros((chunk - m, q.shape[1]))])
        p, _ = fmap(part.T)
        out[a : a + m] = np.asarray(p).T[:m]
    return out


def compute_workspace(desc: RobotDescription, samples: int = 20_000, seed: int = 0,
                      kin: Kinematics | None = None) -> Workspace:
    """Sample the workspace of a robot.

    Args:
        desc: The robot.
        samples: Samples per set (Y-Z slice and 3-D cloud) [-].
        seed: Sampling seed.
        kin: Its kinematics, if already built.

    Returns:
        The workspace and its figures.

    Raises:
        ConfigError: ``samples`` outside [MIN_SAMPLES, MAX_SAMPLES].
    """
    samples = check_samples(samples)
    kin = kin if kin is not None else Kinematics(desc)
    plane_q = plane_configurations(desc, samples, seed)
    cloud_q = cloud_configurations(desc, samples, seed)
    plane = tip_positions(kin, plane_q)
    cloud = tip_positions(kin, cloud_q)
    both = np.vstack([plane, cloud])
    return Workspace(
        robot=desc.name,
        plane_q=plane_q,
        plane_tips=plane,
        cloud_q=cloud_q,
        cloud_tips=cloud,
        reach=float(np.linalg.norm(both, axis=1).max()),
        lateral_reach=float(np.hypot(both[:, 0], both[:, 1]).max()),
        min_height=float(both[:, 2].min()),
        max_height=float(both[:, 2].max()),
    )


def example_shapes(desc: RobotDescription) -> dict[str, Array]:
    """Three planar shapes drawn in the workspace figure: q (2n,) [rad] by label."""
    lim = np.array([s.max_bend for s in desc.sections])
    signs = np.array([1.0 if i % 2 == 0 else -1.0 for i in range(len(lim))])
    shapes = {
        "every section at +max bend": lim,
        "alternating +-max bend": signs * lim,
        "every section at -max/2": -0.5 * lim,
    }
    out = {}
    for label, s in shapes.items():
        q = np.zeros(2 * len(lim))
        q[1::2] = s
        out[label] = q
    return out


def plot_workspace(ws: Workspace, kin: Kinematics, path: Path) -> Path:
    """Draw the Y-Z slice with three example shapes (the paper's Fig. 4).

    The 3-D cloud is not drawn: turned about the base z axis into the plane it
    falls inside the slice (the workspace is axisymmetric), adding only noise.

    Args:
        ws: The workspace.
        kin: Kinematics of the same robot (for the backbones).
        path: PNG to write.

    Returns:
        ``path``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 7.0), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    p = ws.plane_tips
    ax.scatter(1e3 * p[:, 1], 1e3 * p[:, 2], s=1.5, color="#2a6edc", alpha=0.5, lw=0,
               rasterized=True)
    ax.scatter([], [], s=12, color="#2a6edc", label=f"tip, Y-Z slice samples ({len(p)})")
    colors = ("#d62728", "#1eaa50", "#e6781e")
    for (label, q), col in zip(example_shapes(kin.desc).items(), colors, strict=True):
        bb = 1e3 * kin.backbone(q)
        ends, _ = kin.end_frames(q)
        ax.plot(bb[:, 1], bb[:, 2], color=col, lw=2.5, label=label)
        ax.plot(1e3 * ends[:, 1], 1e3 * ends[:, 2], "o", color=col, ms=5, mec="black",
                mew=0.6)
    ax.plot([], [], "o", color="white", mec="black", ms=5, label="section ends")
    ax.plot([0.0], [0.0], "ks", ms=7, label="base")
    ax.set_xlabel("y [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    bends = ", ".join(f"{math.degrees(s.max_bend):.1f}" for s in kin.desc.sections)
    ax.set_title(f"{ws.robot}: workspace in the Y-Z plane (max bend {bends} deg)\n"
                 f"reach {1e3 * ws.reach:.0f} mm, lateral {1e3 * ws.lateral_reach:.0f} mm, "
                 f"tip height {1e3 * ws.min_height:.0f} to {1e3 * ws.max_height:.0f} mm",
                 fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path
