"""Simulated motion capture: tip and disk poses, the ground truth of every metric.

A capture is due once per ``1 / rate_hz`` on a fixed grid (k / rate_hz); the
plant, stepping at 1 kHz, captures at the first tick at or after each grid
time, stamped with that tick's time. Each pose gets independent noise:
position N(0, position_noise_m^2) per axis, and orientation a right
(body-frame) perturbation ``q exp(delta / 2)`` with the rotation vector
``delta`` N(0, angle_noise_rad^2) per axis (quaternions stay unit to rounding
if the true ones are). Defaults are those of an optical
system with marker clusters (e.g. OptiTrack/Vicon: 240 Hz, 0.2 mm, 1 mrad).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from hardware.errors import ConfigError
from hardware.messages import GroundTruth, Pose
from hardware.schema import Table


@dataclass(frozen=True)
class MocapParams:
    """Motion-capture settings.

    Attributes:
        rate_hz: Capture rate [Hz].
        position_noise_m: Standard deviation of each position coordinate [m].
        angle_noise_rad: Standard deviation of each rotation-vector component [rad].
    """

    rate_hz: float = 240.0
    position_noise_m: float = 2e-4
    angle_noise_rad: float = 1e-3


def mocap_params_from_table(t: Table) -> MocapParams:
    """Read the ``[mocap]`` table of config/sim.toml (every key optional).

    Args:
        t: The ``[mocap]`` table.

    Returns:
        The parameters.

    Raises:
        ConfigError: Naming the key on a value out of range or an unknown key.
    """
    d = MocapParams()
    p = MocapParams(
        rate_hz=t.number("rate_hz", d.rate_hz, lo=0.0, hi=1e4, lo_open=True),
        position_noise_m=t.number("position_noise_m", d.position_noise_m, lo=0.0, hi=0.01),
        angle_noise_rad=t.number("angle_noise_rad", d.angle_noise_rad, lo=0.0, hi=0.1),
    )
    t.finish()
    return p


def _capture_function(nbody: int, bodies: Sequence[int], tool_offset: float) -> ca.Function:
    """(xpos, xquat, xmat, noise) -> the noisy (tip, *bodies) poses, (n, 7) row-major.

    The body arrays are MuJoCo's (nbody, 3), (nbody, 4) and (nbody, 9); the
    tip sits ``tool_offset`` along the last body's z axis, with its
    orientation. Same expressions, in the same order, as :meth:`MotionCapture.capture`.
    """
    xp = ca.SX.sym("xpos", 3 * nbody)
    xq = ca.SX.sym("xquat", 4 * nbody)
    xm = ca.SX.sym("xmat", 9 * nbody)
    n = len(bodies) + 1
    z = ca.SX.sym("noise", 7 * n)
    last = bodies[-1]
    poses = []
    for body in bodies:
        poses.append(([xp[3 * body + i] for i in range(3)],
                      [xq[4 * body + i] for i in range(4)]))
    pos, quat = poses[-1]
    if tool_offset != 0.0:
        mz = [xm[9 * last + 2], xm[9 * last + 5], xm[9 * last + 8]]
        pos = [pos[i] + mz[i] * tool_offset for i in range(3)]
    poses.insert(0, (pos, quat))
    out = []
    for k, ((x, y, zz), (a, b, c, d)) in enumerate(poses):
        u, v, w, e, f, g, h = (z[7 * k + i] for i in range(7))
        out += [x + u, y + v, zz + w,
                a * e - b * f - c * g - d * h, a * f + b * e + c * h - d * g,
                a * g - b * h + c * e + d * f, a * h + b * g - c * f + d * e]
    return ca.Function("mocap_capture", [xp, xq, xm, z], [ca.vertcat(*out)])


class MotionCapture:
    """Noisy tip and disk poses at a fixed rate.

    Args:
        params: Settings.
        rng: Random generator for the noise.
        block: Captures of noise drawn at a time [-].
    """

    def __init__(self, params: MocapParams, rng: np.random.Generator, block: int = 240) -> None:
        if not (math.isfinite(params.rate_hz) and params.rate_hz > 0.0):
            raise ConfigError("MocapParams", "rate_hz", params.rate_hz, "a positive rate [Hz]")
        self.params = params
        self._rng = rng
        self._block = block
        self._next = 0  # index of the next grid time k / rate_hz
        self._noise: list[list[list[float]]] = []
        self._n = 0  # poses per capture the noise was drawn for
        self._row = 0
        self.captures = 0
        self._view = memoryview(b"")
        self._bound: tuple[Any, Any, NDArray[np.float64]] | None = None

    def bind(self, xpos: NDArray[np.float64], xquat: NDArray[np.float64],
             xmat: NDArray[np.float64], bodies: Sequence[int], tool_offset: float) -> None:
        """Capture with :meth:`capture_bound` straight from body pose arrays.

        Args:
            xpos: Body positions (nbody, 3), e.g. MuJoCo's ``data.xpos`` [m].
            xquat: Body orientations (nbody, 4), unit (w, x, y, z) [-].
            xmat: Body rotation matrices (nbody, 9) [-].
            bodies: Rows of the captured disks, base to tip.
            tool_offset: Tip point beyond the last disk along its z axis [m].

        Raises:
            ValueError: If the arrays are not C-contiguous float64 of those shapes.
        """
        nb = xpos.shape[0]
        for a, w in ((xpos, 3), (xquat, 4), (xmat, 9)):
            if a.shape != (nb, w) or a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError("bind wants C-contiguous float64 (nbody, 3/4/9) arrays")
        fun = _capture_function(nb, list(bodies), tool_offset)
        buf, ev = fun.buffer()
        out = np.zeros(7 * (len(bodies) + 1))
        for i, a in enumerate((xpos, xquat, xmat)):
            buf.set_arg(i, memoryview(a.reshape(-1)))  # type: ignore[call-arg,arg-type]
        buf.set_res(0, memoryview(out))  # type: ignore[call-arg,arg-type]
        self._bound = (buf, ev, out)

    def capture_bound(self, t: float) -> GroundTruth:
        """:meth:`capture` of the current poses in the arrays given to :meth:`bind`.

        The same noise stream and the same result as ``capture`` of those poses.

        Raises:
            ValueError: If nothing was bound.
        """
        if self._bound is None:
            raise ValueError("MotionCapture.capture_bound before bind()")
        buf, ev, out = self._bound
        n = out.size // 7
        if self._n != n or self._row == self._block:
            self._draw(n)
        buf.set_arg(3, self._view[7 * n * self._row : 7 * n * (self._row + 1)])
        self._row += 1
        self.captures += 1
        ev()
        r = out.tolist()
        new = tuple.__new__  # Pose is a NamedTuple: build it without its __new__ wrapper
        poses = [new(Pose, ((r[i], r[i + 1], r[i + 2]), (r[i + 3], r[i + 4], r[i + 5], r[i + 6])))
                 for i in range(0, 7 * n, 7)]
        return GroundTruth(t, poses[0], tuple(poses[1:]))

    def due(self, t: float) -> bool:
        """Whether a capture is due at ``t``; True once per capture period.

        A True answer consumes the period: the next True comes at the first
        ``t`` at or after the next grid time.

        Args:
            t: Current time [s].
        """
        r = self.params.rate_hz
        if t * r + 1e-9 < self._next:
            return False
        self._next = math.floor(t * r + 1e-9) + 1
        return True

    def capture(self, t: float, tip: Pose, disks: Sequence[Pose]) -> GroundTruth:
        """One noisy capture of the true poses.

        Args:
            t: Capture time [s].
            tip: True tip pose, base frame.
            disks: True disk poses, base to tip, base frame.

        Returns:
            The captured poses, stamped ``t``.
        """
        n = len(disks) + 1
        if self._n != n or self._row == self._block:
            self._draw(n)
        noise = self._noise[self._row]
        self._row += 1
        self.captures += 1
        # Plain floats: for ~16 poses this beats numpy's per-call overhead 2x.
        new = tuple.__new__
        out = []
        for pose, (u, v, w, e, f, g, h) in zip((tip, *disks), noise, strict=True):
            x, y, z = pose.position
            a, b, c, d = pose.quat
            # q * dq: the noise rotation acts in the body frame.
            out.append(new(Pose, ((x + u, y + v, z + w),
                                  (a * e - b * f - c * g - d * h, a * f + b * e + c * h - d * g,
                                   a * g - b * h + c * e + d * f, a * h + b * g - c * f + d * e))))
        return GroundTruth(t, out[0], tuple(out[1:]))

    def _draw(self, n: int) -> None:
        """Draw the noise of the next ``block`` captures of ``n`` poses."""
        p = self.params
        z = self._rng.standard_normal((self._block, n, 6))
        half = 0.5 * p.angle_noise_rad * z[..., 3:]
        ang = np.sqrt(np.sum(half * half, axis=-1, keepdims=True))
        noise = np.empty((self._block, n, 7))
        noise[..., :3] = p.position_noise_m * z[..., :3]
        noise[..., 3:4] = np.cos(ang)
        noise[..., 4:] = half * np.sinc(ang / math.pi)  # sin(ang) / ang, exact at 0
        self._noise = noise.tolist()
        self._view = memoryview(noise.reshape(-1))  # type: ignore[arg-type]
        self._n = n
        self._row = 0
