"""The plant's rod model against SoRoSim's Cosserat statics.

The reference data (``../shared/data/sorosim``, see its README) holds 500
static shapes per rod, computed by the SoRoSim Cosserat-rod solver and
bundled by opencr-mujoco: a rod clamped at s = 0, loaded by its weight under
a gravity vector of any direction and by one wrench at mid-length and one at
the tip (fixed directions in the file frame). Here the *same chain generator*
as the robot's backbone (:func:`hardware.sim.model.rod_mjcf`) builds a bare
rod of the same material, the loads are applied (the wrenches through
``mj_applyFT`` at the mid and tip nodes, every step), the rod relaxes to rest
under damping, and its tip is compared with the reference tip.

Frames: the file's rod lies along its x axis; the plant's along +z. File
vectors (gravity, forces, moments, positions) map by
``v_sim = R v_file``, ``R = [[0,0,1],[0,-1,0],[1,0,0]]`` (a proper rotation,
as in opencr-mujoco).

The ball joints' stiffness is isotropic, so the model's torsional stiffness
equals EI where a round rod has GJ = EI / (1 + nu); the reference's Poisson
ratio is not in the data. The error this leaves is part of the figure.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import NDArray

from hardware.errors import DataError
from hardware.sim.model import RodSpec, rod_mjcf, set_backbone_damping

Array = NDArray[np.float64]

#: File frame -> plant frame (opencr-mujoco's mapping).
FILE_TO_SIM = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])

#: The two reference rods (materials from the data README).
RODS: dict[str, RodSpec] = {
    "SpringSteelRodMuJoCo": RodSpec("SpringSteelRodMuJoCo", 0.6, 0.8e-3, 200e9, 7870.0),
    "TPURodMuJoCo": RodSpec("TPURodMuJoCo", 0.4, 5e-3, 70e6, 1200.0),
}

#: Where the reference data lives, relative to the repository root.
DEFAULT_DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "sorosim"


@dataclass(frozen=True, eq=False)
class RodShape:
    """One reference static shape (file frame).

    Attributes:
        gravity: Gravity vector [m/s^2].
        mid_force: Force at mid-length [N].
        mid_moment: Moment at mid-length [N m].
        tip_force: Force at the tip [N].
        tip_moment: Moment at the tip [N m].
        stations: Backbone positions at the stations, (14, 3) [m]; the last is the tip.
    """

    gravity: Array
    mid_force: Array
    mid_moment: Array
    tip_force: Array
    tip_moment: Array
    stations: Array

    @property
    def tip(self) -> Array:
        """Reference tip position (file frame) [m]."""
        return self.stations[-1]


def load_shapes(path: str | Path) -> list[RodShape]:
    """Read a SoRoSim ``*_dataStatics.csv`` file.

    Args:
        path: The CSV file.

    Returns:
        The shapes, in file order.

    Raises:
        DataError: If the file is missing or not in the documented layout.
    """
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise DataError(f"SoRoSim reference file not found: {p}") from None
    if len(rows) < 8 or rows[0][:4] != ["rowLabel", "gravity", "mid_wrench", "tip_wrench"]:
        raise DataError(f"{p}: expected a header 'rowLabel,gravity,mid_wrench,tip_wrench,...'")
    body = rows[2:]
    if len(body) % 6:
        raise DataError(f"{p}: {len(body)} data rows, not a multiple of 6")
    order = ("EulX", "EulY", "EulZ", "Px", "Py", "Pz")
    shapes = []
    for i in range(0, len(body), 6):
        block = body[i : i + 6]
        labels = tuple(r[0].split("_")[0] for r in block)
        if labels != order:
            raise DataError(f"{p}: rows {i + 3}..{i + 8} are {labels}, expected {order}")
        try:
            v = np.array([[float(x) for x in r[1:]] for r in block])
        except ValueError as exc:
            raise DataError(f"{p}: rows {i + 3}..{i + 8}: {exc}") from None
        eul, pos = v[:3], v[3:]
        shapes.append(RodShape(
            gravity=pos[:, 0].copy(), mid_force=pos[:, 1].copy(), mid_moment=eul[:, 1].copy(),
            tip_force=pos[:, 2].copy(), tip_moment=eul[:, 2].copy(),
            stations=pos[:, 3:].T.copy(),
        ))
    return shapes


class RodRelaxer:
    """A bare rod model that relaxes to rest under given loads.

    Args:
        rod: The rod.
        segments: Number of joints; even, so mid-length is a node [-].
        timestep: MuJoCo step [s].
    """

    def __init__(self, rod: RodSpec, segments: int = 20, timestep: float = 1e-3) -> None:
        if segments % 2:
            raise DataError(f"segments must be even (mid-length node), got {segments}")
        self.rod = rod
        self.segments = segments
        gap = rod.length / segments
        # Statics do not depend on inertia: enough armature keeps the stiff
        # short-wavelength modes stable at this step, and near-critical damping
        # of the first mode lets the rod settle fast.
        armature = 4.0 * rod.bending_stiffness / gap * timestep**2
        self.model = mujoco.MjModel.from_xml_string(
            rod_mjcf(rod, segments, timestep, (0.0, 0.0, 0.0), armature))
        set_backbone_damping(self.model, 0.8)
        self.data = mujoco.MjData(self.model)
        self._mid = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY,
                                          f"n{segments // 2}"))
        self._tip = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"n{segments}"))

    def solve(self, shape: RodShape, max_time: float = 20.0, tol: float = 1e-5) -> Array:
        """Relax the rod under a shape's loads.

        Args:
            shape: The loads (file frame).
            max_time: Longest simulated time [s].
            tol: Rest criterion on the largest joint speed [rad/s].

        Returns:
            The tip position in the file frame [m].

        Raises:
            DataError: If the rod does not come to rest within ``max_time``.
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.opt.gravity[:] = FILE_TO_SIM @ shape.gravity
        loads = [(self._mid, FILE_TO_SIM @ shape.mid_force, FILE_TO_SIM @ shape.mid_moment),
                 (self._tip, FILE_TO_SIM @ shape.tip_force, FILE_TO_SIM @ shape.tip_moment)]
        n = int(max_time / m.opt.timestep)
        check = max(1, int(0.05 / m.opt.timestep))
        for i in range(n):
            mujoco.mj_kinematics(m, d)
            d.qfrc_applied[:] = 0.0
            for body, f, tq in loads:
                mujoco.mj_applyFT(m, d, f, tq, d.xpos[body], body, d.qfrc_applied)
            mujoco.mj_step(m, d)
            if i % check == check - 1 and float(np.max(np.abs(d.qvel))) < tol:
                break
        else:
            raise DataError(f"{self.rod.name}: rod did not come to rest in {max_time} s")
        mujoco.mj_kinematics(m, d)
        return np.asarray(FILE_TO_SIM.T @ d.xpos[self._tip], dtype=float)


def sorosim_check(data_dir: str | Path = DEFAULT_DATA, n_shapes: int | None = None,
                  segments: int = 20) -> dict[str, dict[str, float]]:
    """Tip error of the rod model against the SoRoSim reference, per rod.

    Args:
        data_dir: Folder holding ``<rod>_dataStatics.csv``.
        n_shapes: Use the first ``n_shapes`` shapes of each file (None: all 500).
        segments: Joints of the rod model [-].

    Returns:
        Per rod name: ``mean_tip_error_pct`` and ``max_tip_error_pct`` (tip
        position error as a percentage of rod length), ``n_shapes``,
        ``mean_tip_deflection_pct`` (how far the reference tips are from the
        straight rod's, for scale) and ``segments``.
    """
    out: dict[str, dict[str, float]] = {}
    for name, rod in RODS.items():
        shapes = load_shapes(Path(data_dir) / f"{name}_dataStatics.csv")
        if n_shapes is not None:
            shapes = shapes[:n_shapes]
        relax = RodRelaxer(rod, segments)
        errs = []
        defl = []
        straight = np.array([rod.length, 0.0, 0.0])
        for sh in shapes:
            tip = relax.solve(sh)
            errs.append(float(np.linalg.norm(tip - sh.tip)) / rod.length * 100.0)
            defl.append(float(np.linalg.norm(sh.tip - straight)) / rod.length * 100.0)
        out[name] = {
            "mean_tip_error_pct": float(np.mean(errs)),
            "max_tip_error_pct": float(np.max(errs)),
            "mean_tip_deflection_pct": float(np.mean(defl)),
            "n_shapes": float(len(shapes)),
            "segments": float(segments),
        }
    return out

