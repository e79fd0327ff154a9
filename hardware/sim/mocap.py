"""Simulated motion capture: tip and disk poses, the ground truth of every metric.

A capture is due once per ``1 / rate_hz`` on a fixed grid (k / rate_hz); the
plant, stepping at 1 kHz, captures at the first tick at or after each grid
time, stamped with that tick's time. Each pose gets independent noise:
position N(0, position_noise_m^2) per axis, and orientation a right
(body-frame) perturbation ``q exp(delta / 2)`` with the rotation vector
``delta`` N(0, angle_noise_rad^2) per axis. Defaults are those of an optical
system with marker clusters (e.g. OptiTrack/Vicon: 240 Hz, 0.2 mm, 1 mrad).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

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
        self._noise = np.empty((0, 0, 6))
        self._row = 0
        self.captures = 0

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
        poses = [tip, *disks]
        n = len(poses)
        if self._noise.shape[1] != n or self._row == self._noise.shape[0]:
            self._draw(n)
        w = self._noise[self._row]
        self._row += 1
        self.captures += 1
        pos = np.array([p.position for p in poses], dtype=np.float64)
        q = np.array([p.quat for p in poses], dtype=np.float64)
        pos += w[:, :3]
        # Right-multiply by exp(delta): the perturbation is in the body frame.
        half = 0.5 * w[:, 3:]
        ang = np.sqrt(np.einsum("ij,ij->i", half, half))
        c = np.cos(ang)
        s = np.sinc(ang / math.pi)  # sin(ang) / ang, exact at 0
        d = half * s[:, None]
        w0, v = q[:, :1], q[:, 1:]
        out = np.empty_like(q)
        out[:, 0] = w0[:, 0] * c - np.einsum("ij,ij->i", v, d)
        out[:, 1:] = w0 * d + c[:, None] * v + np.cross(v, d)
        out /= np.sqrt(np.einsum("ij,ij->i", out, out))[:, None]
        pl = pos.tolist()
        ql = out.tolist()
        new = tuple.__new__
        made = [new(Pose, (tuple(a), tuple(b))) for a, b in zip(pl, ql, strict=True)]
        return GroundTruth(t, made[0], tuple(made[1:]))

    def _draw(self, n: int) -> None:
        p = self.params
        z = self._rng.standard_normal((self._block, n, 6))
        z[..., :3] *= p.position_noise_m
        z[..., 3:] *= p.angle_noise_rad
        self._noise = z
        self._row = 0
