"""The tendon drive: motor servos, gear backlash, encoders, tendon friction.

Motors. Each motor is a position servo. Per step of length dt, with
e = target - x:

    v_des = clip(K e, +-min(v_max, sqrt(2 a_max |e|)))    (can still stop in time)
    v    += clip(v_des - v, +-a_max dt)
    x    += v dt

so the shaft x never exceeds the velocity and acceleration limits. The spool
(output) angle follows the shaft through a gear backlash of width b (a play
element): ``spool = clip(spool, x - b/2, x + b/2)``. The encoder sits on the
shaft, before the backlash, and reads whole counts (``round(x / lsb) lsb``,
lsb = 2 pi / counts), as on a hobby servo, so the spool's lag in the play is
invisible to it.

Tendons. Each tendon is an elastic cable of stiffness k with rest length
``c = rest + W spool`` (W the winding matrix), plus friction in the disk
holes: an elasto-plastic (Dahl-type) element, a stick spring of stiffness
sigma (= k) anchored at length A, whose anchor is dragged along once its
force would exceed f:

    tension = k (L - c) + sigma (L - A),   A <- clip(A, L - f/sigma, L + f/sigma)

So friction adds up to f to the tension while the path length L grows and
takes up to f from it while it shrinks, and a sticking tendon holds its
length against changes of up to 2 f. Both springs act through one MuJoCo
tension-only position actuator of gain ``k + sigma`` (see
:mod:`hardware.sim.model`), with ``ctrl = (k c + sigma A) / (k + sigma)``:
MuJoCo evaluates the stick spring at the current length (a spring computed
here from the previous step's length would lag by one step, act as negative
damping and make the tendons chatter). The anchor moves after each step.
With f = 0 (or MuJoCo's own tendon frictionloss, see
:mod:`hardware.sim.config`) sigma is 0 and ``ctrl = c``.

One step of all of it is a single compiled CasADi function evaluated through
``Function.buffer()`` on preallocated arrays (the MuJoCo tendon lengths and
actuator controls are bound directly), about 1 us, where the same maths as
numpy calls on tiny arrays costs some 20 us per physics step.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from hardware.description import Motors

Array = NDArray[np.float64]


def _drive_function(n_m: int, n_t: int, n_v: int, limits: Motors, bandwidth: float,
                    dt: float, half_play: float, lsb: float, winding: Array, rest: Array,
                    stiffness: Array, stick: Array, friction: float) -> ca.Function:
    """The one-step map (target, state, L, qvel) -> (new state, ctrl, encoder, |qvel|^2)."""
    tgt = ca.SX.sym("target", n_m)
    s = ca.SX.sym("state", 3 * n_m + n_t)
    length = ca.SX.sym("length", n_t)
    qvel = ca.SX.sym("qvel", n_v)
    x, v, sp = s[:n_m], s[n_m : 2 * n_m], s[2 * n_m : 3 * n_m]
    anchor = s[3 * n_m :]
    e = tgt - x
    lim = ca.fmin(limits.max_velocity, ca.sqrt(2.0 * limits.max_acceleration * ca.fabs(e)))
    vd = ca.fmin(ca.fmax(bandwidth * e, -lim), lim)
    adt = limits.max_acceleration * dt
    v1 = v + ca.fmin(ca.fmax(vd - v, -adt), adt)
    x1 = x + v1 * dt
    sp1 = ca.fmin(ca.fmax(sp, x1 - half_play), x1 + half_play)
    k = ca.DM(stiffness)
    sig = ca.DM(stick)
    slip = ca.DM(np.where(stick > 0.0, friction / np.where(stick > 0.0, stick, 1.0), 0.0))
    a1 = ca.fmin(ca.fmax(anchor, length - slip), length + slip)
    cable = ca.DM(rest) + ca.DM(winding) @ sp1
    ctrl = (k * cable + sig * a1) / (k + sig)
    enc = ca.floor(x1 / lsb + 0.5) * lsb if lsb > 0.0 else x1
    return ca.Function("tendon_drive", [tgt, s, length, qvel],
                       [ca.vertcat(x1, v1, sp1, a1), ctrl, enc, ca.sumsqr(qvel)])


class TendonDrive:
    """The motors and tendons of a robot, stepped in place.

    Args:
        limits: Velocity, acceleration, backlash and encoder figures (robot.toml).
        bandwidth: Position-loop gain K [1/s].
        dt: Step length [s].
        winding: W (n_tendons x n_motors) [m/rad].
        rest: Cable rest lengths with the motors at zero [m].
        stiffness: Cable stiffness k of each tendon [N/m].
        stick: Stick stiffness sigma of each tendon's friction [N/m] (0: none).
        friction: Friction strength f of each tendon [N].
        length: The tendon path lengths L, read at each step (bind MuJoCo's
            ``data.ten_length``) [m].
        ctrl: Where the cable rest lengths are written (bind ``data.ctrl``) [m].
        qvel: The plant's joint velocities (bind ``data.qvel``); each step
            also reports their squared norm in :attr:`qvel_sq`, a free
            divergence check [rad^2/s^2].
        backlash: Whether the gear backlash is modelled.
        quantize: Whether the encoder rounds to whole counts.
    """

    def __init__(self, limits: Motors, bandwidth: float, dt: float, winding: Array,
                 rest: Array, stiffness: Array, stick: Array, friction: float, length: Array,
                 ctrl: Array, qvel: Array, backlash: bool = True,
                 quantize: bool = True) -> None:
        n_t, n_m = winding.shape
        self.n = n_m
        self.n_tendons = n_t
        self.limits = limits
        self.dt = dt
        self.half_play = 0.5 * limits.backlash if backlash else 0.0
        self.lsb = 2.0 * math.pi / limits.encoder_counts if quantize else 0.0
        for name, a, n in (("length", length, n_t), ("ctrl", ctrl, n_t),
                           ("qvel", qvel, qvel.size)):
            if a.shape != (n,) or a.dtype != np.float64 or not a.flags.c_contiguous:
                raise ValueError(f"{name} must be a contiguous float64 array of shape ({n},)")
        self._k = np.asarray(stiffness, dtype=float).copy()
        self._sigma = np.asarray(stick, dtype=float).copy()
        self._fun = _drive_function(n_m, n_t, qvel.size, limits, bandwidth, dt, self.half_play,
                                    self.lsb,
                                    np.asarray(winding, float), np.asarray(rest, float),
                                    self._k, self._sigma, friction)
        self._rest = np.asarray(rest, dtype=float).copy()
        self.target = np.zeros(n_m)
        self._state = np.zeros(3 * n_m + n_t)
        self._new = np.zeros_like(self._state)
        self._enc = np.zeros(n_m)
        #: Squared norm of the plant's qvel at the last step [rad^2/s^2].
        self.qvel_sq = np.zeros(1)
        self._length = length
        self._ctrl = ctrl
        self._buf, self._eval = self._fun.buffer()
        # the stubs want (index, buffer, size); the runtime takes a memoryview
        for i, a in enumerate((self.target, self._state, length, qvel)):
            self._buf.set_arg(i, memoryview(a))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(0, memoryview(self._new))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(1, memoryview(ctrl))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(2, memoryview(self._enc))  # type: ignore[call-arg,arg-type]
        self._buf.set_res(3, memoryview(self.qvel_sq))  # type: ignore[call-arg,arg-type]

    # state views
    @property
    def shaft(self) -> Array:
        """Shaft angles x [rad] (a view)."""
        return self._state[: self.n]

    @property
    def velocity(self) -> Array:
        """Shaft velocities [rad/s] (a view)."""
        return self._state[self.n : 2 * self.n]

    @property
    def spool(self) -> Array:
        """Spool (output) angles after the backlash [rad] (a view)."""
        return self._state[2 * self.n : 3 * self.n]

    @property
    def friction(self) -> Array:
        """Friction force of each tendon at the current lengths, added to its tension [N]."""
        return np.asarray(self._sigma * (self._length - self._state[3 * self.n :]))

    def reset(self) -> None:
        """Motors at rest at zero, spools centred, friction relaxed; writes ctrl."""
        self.target[:] = 0.0
        self._state[:] = 0.0
        self._enc[:] = 0.0
        self._state[3 * self.n :] = self._length
        self._ctrl[:] = (self._k * self._rest + self._sigma * self._length) / (
            self._k + self._sigma)

    def set_target(self, angles: Array) -> None:
        """Set the setpoint of every motor [rad]."""
        self.target[:] = angles

    def step(self) -> None:
        """One step: friction anchors from the latest tendon lengths, motors, then ctrl."""
        self._eval()
        self._state[:] = self._new

    def at_rest(self, tol: float = 1e-9) -> bool:
        """Whether every shaft is at its target and still."""
        e = float(np.max(np.abs(self.target - self.shaft)))
        return e < tol and float(np.max(np.abs(self.velocity))) < tol

    def encoder(self) -> Array:
        """Encoder angle of every shaft after the last step [rad] (a new array)."""
        return self._enc.copy()
