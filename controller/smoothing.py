"""Jerk-limited smoothing of the motor commands with ruckig (DESIGN section 4, step 4).

Each tick the IK's motor command alpha_cmd = M q_cmd, with its velocity as
feed-forward, drives one ruckig online update per motor; the first sample of
the new trajectory is the motor setpoint, and ruckig's output is passed back
as the next tick's current state. Every motor keeps its own velocity,
acceleration and jerk limits, and the motors are not time-synchronised (they
are independent axes; synchronising them to the slowest one would lag the
others and double the cost).

Two ruckig control interfaces are offered:

- ``velocity`` (default): the velocity target is the feed-forward plus a
  correction toward the target position, v = v_ff + sign(e) min(K |e|,
  sqrt(2 b a_max |e|)) (proportional near the target, the braking curve far
  from it), clipped to v_max; ruckig shapes the velocity change within the
  acceleration and jerk limits. Ruckig does not bound velocity in this
  interface, but with |v_target| <= v_max and zero target acceleration each
  profile peaks at the larger of the target and the current state's braking
  velocity, so v_max holds by induction (and is checked by the tests).
- ``position``: the target state is (position, velocity, acceleration),
  with the acceleration taken from the finite difference of the target
  velocity unless given. Ruckig treats that state as fixed, so once the
  output is ahead of a moving target it plans a loop back through it: on
  the IK's command while tracking a circle with roll/pitch this swung up to
  0.36 rad, against 0.014 rad in the velocity interface (both at the
  reference limits). Without the target acceleration it is worse still
  (0.24 rad on a 1.5 rad, 0.5 Hz sine, against 6 mrad with it).

Targets are clipped to what ruckig accepts (|v| <= v_max, |a| <= a_max, and a
target state it can reach without exceeding v_max). A target with NaN or
inf is refused and counted, and the last accepted one is kept.

The lag of the smoothed command behind the target is estimated per window by
least squares, tau = sum(e . v) / sum(v . v) with e = target - smoothed and v
the target velocity (e = tau v for a pure delay), over windows with enough
motion; :meth:`MotorSmoother.lag_summary` reports it with the position error.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import ruckig
from numpy.typing import ArrayLike, NDArray

from estimation.compiled import FastFunction, compile_native
from hardware.description import RobotDescription
from hardware.errors import ConfigError, SolverError

Array = NDArray[np.float64]

_MARGIN = 1.0 - 1e-9  # keeps clipped targets strictly inside ruckig's checks
INTERFACES = ("velocity", "position")


class LagWindow(NamedTuple):
    """One lag estimate.

    Attributes:
        t_end: Smoother time at the end of the window [s].
        lag: Least-squares time lag of the smoothed command [s].
        error_rms: RMS of target - smoothed over the window, all motors [rad].
    """

    t_end: float
    lag: float
    error_rms: float


def _limits(value: ArrayLike, n: int, key: str, unit: str) -> Array:
    v = np.broadcast_to(np.asarray(value, float), (n,)).copy()
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ConfigError("MotorSmoother", key, value, f"finite and > 0 [{unit}], scalar or {n}")
    return v


class MotorSmoother:
    """Ruckig online trajectory generation over the motor angles.

    Args:
        n_motors: Number of motors [-].
        dt: Control period [s].
        max_velocity: Velocity limit per motor (scalar or n) [rad/s].
        max_acceleration: Acceleration limit per motor [rad/s^2].
        max_jerk: Jerk limit per motor [rad/s^3].
        initial_position: Starting motor angles (n,) [rad]; zeros if None.
        interface: ``velocity`` or ``position`` (see the module docstring).
        gain: Position-error gain K of the velocity interface [1/s].
        brake: Fraction b of a_max the velocity interface's braking curve
            assumes [-].
        lag_window: Length of one lag-estimation window [s].
        min_speed: RMS target speed below which a window gives no lag
            estimate (the lag is unobservable at rest) [rad/s].
        keep_windows: Most recent lag windows kept in :attr:`windows` [-]
            (the summary covers every window).

    Attributes:
        position: Smoothed setpoint (n,) [rad], updated in place each tick.
        ticks: Updates since construction [-].
        t: Smoother time, ticks times dt [s].
        rejected: Targets refused as not finite (the last one was kept) [-].
        windows: The latest ``keep_windows`` lag estimates, one per window with
            motion (bounded: a long run keeps constant memory).
    """

    def __init__(
        self,
        n_motors: int,
        dt: float,
        max_velocity: ArrayLike,
        max_acceleration: ArrayLike,
        max_jerk: ArrayLike,
        initial_position: ArrayLike | None = None,
        interface: str = "velocity",
        gain: float = 20.0,
        brake: float = 0.5,
        lag_window: float = 0.5,
        min_speed: float = 0.02,
        keep_windows: int = 256,
    ) -> None:
        src = "MotorSmoother"
        if not (isinstance(n_motors, int) and n_motors >= 1):
            raise ConfigError(src, "n_motors", n_motors, "an integer >= 1")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigError(src, "dt", dt, "finite and > 0 [s]")
        if interface not in INTERFACES:
            raise ConfigError(src, "interface", interface, " or ".join(INTERFACES))
        if not (math.isfinite(gain) and gain > 0):
            raise ConfigError(src, "gain", gain, "finite and > 0 [1/s]")
        if not 0 < brake <= 1:
            raise ConfigError(src, "brake", brake, "in (0, 1]")
        if not (math.isfinite(lag_window) and lag_window >= dt):
            raise ConfigError(src, "lag_window", lag_window, f">= dt = {dt} [s]")
        if not (isinstance(keep_windows, int) and keep_windows >= 1):
            raise ConfigError(src, "keep_windows", keep_windows, "an integer >= 1")
        n = n_motors
        self.n = n
        self.dt = float(dt)
        self.interface = interface
        self.gain = float(gain)
        self.brake = float(brake)
        self.max_velocity = _limits(max_velocity, n, "max_velocity", "rad/s")
        self.max_acceleration = _limits(max_acceleration, n, "max_acceleration", "rad/s^2")
        self.max_jerk = _limits(max_jerk, n, "max_jerk", "rad/s^3")
        p0 = np.zeros(n) if initial_position is None else np.asarray(initial_position, float)
        if p0.shape != (n,) or not np.all(np.isfinite(p0)):
            raise ConfigError(src, "initial_position", p0.tolist(), f"{n} finite angles [rad]")

        self._velocity_mode = interface == "velocity"
        self._otg = ruckig.Ruckig(n, self.dt)
        self._inp = ruckig.InputParameter(n)
        self._out = ruckig.OutputParameter(n)
        inp = self._inp
        inp.control_interface = (ruckig.ControlInterface.Velocity if self._velocity_mode
                                 else ruckig.ControlInterface.Position)
        inp.max_velocity = self.max_velocity.tolist()
        inp.max_acceleration = self.max_acceleration.tolist()
        inp.max_jerk = self.max_jerk.tolist()
        inp.synchronization = ruckig.Synchronization.No

        # Compiled C (cached): in CasADi's VM these cost ~11 and ~4 us a tick.
        self._pre = FastFunction(compile_native(self._build_pre())[0])
        self._post = FastFunction(compile_native(self._build_post())[0])
        self.position = self._post.args[2]  # the setpoint is the post input itself
        self.ticks = 0
        self.t = 0.0
        self.rejected = 0
        self._window_ticks = max(1, round(lag_window / self.dt))
        self._min_vv = min_speed**2 * n * self._window_ticks
        self._k = 0
        self.windows: deque[LagWindow] = deque(maxlen=keep_windows)
        self._lag_n = 0  # every window's lag, summed and maxed (windows keeps the latest)
        self._lag_sum = 0.0
        self._lag_max = -math.inf
        self._fresh = True
        self.reset(p0)
        self._post.args[3][:] = 0.0

    @classmethod
    def from_description(cls, desc: RobotDescription, dt: float,
                         initial_position: ArrayLike | None = None,
                         **options: Any) -> MotorSmoother:
        """A smoother with the motor limits of a robot description.

        Args:
            desc: The robot description (``desc.motors`` gives the limits).
            dt: Control period [s].
            initial_position: Starting motor angles [rad]; zeros if None.
            **options: Further :class:`MotorSmoother` arguments.
        """
        m = desc.motors
        return cls(desc.n_motors, dt, m.max_velocity, m.max_acceleration, m.max_jerk,
                   initial_position, **options)

    @property
    def velocity(self) -> Array:
        """Velocity of the setpoint (n,) [rad/s] (a copy)."""
        return np.array(self._inp.current_velocity, float)

    @property
    def acceleration(self) -> Array:
        """Acceleration of the setpoint (n,) [rad/s^2] (a copy)."""
        return np.array(self._inp.current_acceleration, float)

    # ------------------------------------------------------------------ build
    def _build_pre(self) -> ca.Function:
        # Clip the target to a state ruckig accepts; the velocity interface's
        # velocity target; the position interface's target acceleration.
        n = self.n
        p = ca.SX.sym("p", n)
        v = ca.SX.sym("v", n)
        v_prev = ca.SX.sym("v_prev", n)
        a_in = ca.SX.sym("a", n)
        mode = ca.SX.sym("mode")  # 0 zero, 1 finite difference, 2 given
        p_cur = ca.SX.sym("p_cur", n)
        vmax = ca.DM(self.max_velocity * _MARGIN)
        amax = ca.DM(self.max_acceleration * _MARGIN)
        jmax = ca.DM(self.max_jerk)
        vc = ca.fmin(ca.fmax(v, -vmax), vmax)
        a_fd = (vc - v_prev) / self.dt
        a = ca.if_else(mode > 1.5, a_in, ca.if_else(mode > 0.5, a_fd, ca.DM.zeros(n)))
        a = ca.fmin(ca.fmax(a, -amax), amax)
        # Either way round, bringing a to zero at the jerk limit changes |v| by
        # a^2 / (2 j): arriving decelerated, the approach was that much faster;
        # leaving accelerated, the motion after the target will be. Both must
        # stay within v_max.
        cap = ca.sqrt(2.0 * jmax * ca.fmax(vmax - ca.fabs(vc), 0.0)) * _MARGIN
        a = ca.fmin(ca.fmax(a, -cap), cap)
        e = p - p_cur
        mag = ca.fmin(self.gain * ca.fabs(e), ca.sqrt(2.0 * self.brake * amax * ca.fabs(e)))
        v_cmd = ca.fmin(ca.fmax(vc + ca.sign(e) * mag, -vmax), vmax)
        out = ca.vertcat(p, vc, a, v_cmd)
        # The last entry flags NaN/inf in any input used (clipping would hide inf).
        raw = ca.sum1(p) + ca.sum1(v) + ca.if_else(mode > 1.5, ca.sum1(a_in), 0.0)
        return ca.Function("tdcr_smoother_pre", [p, v, v_prev, a_in, mode, p_cur],
                           [ca.vertcat(out, ca.sum1(out) + 1e-300 * raw)])

    def _build_post(self) -> ca.Function:
        # Running sums: window e . v, v . v, e . e; overall max |e| and sum e . e.
        n = self.n
        target = ca.SX.sym("target", n)
        v = ca.SX.sym("v", n)
        pos = ca.SX.sym("pos", n)
        acc = ca.SX.sym("acc", 5)
        e = target - pos
        ee = ca.dot(e, e)
        return ca.Function("tdcr_smoother_post", [target, v, pos, acc], [ca.vertcat(
            acc[0] + ca.dot(e, v), acc[1] + ca.dot(v, v), acc[2] + ee,
            ca.fmax(acc[3], ca.mmax(ca.fabs(e))), acc[4] + ee)])

    # ------------------------------------------------------------------- tick
    def update(
        self,
        target_position: Array,
        target_velocity: Array,
        target_acceleration: Array | None = None,
    ) -> Array:
        """Advance one tick toward a new target.

        Args:
            target_position: Target motor angles (n,) [rad] (the IK command).
            target_velocity: Their velocity, the feed-forward (n,) [rad/s].
            target_acceleration: Their acceleration (n,) [rad/s^2], used by the
                position interface; None takes the finite difference of
                successive target velocities. The velocity interface ignores it.

        Returns:
            The smoothed setpoint (n,) [rad]: :attr:`position`, updated in place.

        Raises:
            SolverError: If ruckig fails, naming the result, the current
                state and the target.
        """
        pre = self._pre
        a = pre.args
        a[0][:] = target_position
        a[1][:] = target_velocity
        if target_acceleration is not None:
            a[3][:] = target_acceleration
            a[4][0] = 2.0
        else:
            a[4][0] = 0.0 if self._fresh else 1.0
        a[5][:] = self.position
        pre()
        out = pre.res[0]
        post = self._post
        if not math.isfinite(out[-1]):
            self.rejected += 1  # go on toward the last accepted target
            a[0][:] = post.args[0]
            a[1][:] = post.args[1]
            a[4][0] = 1.0
            pre()
        n = self.n
        inp = self._inp
        if self._velocity_mode:
            inp.target_velocity = out[3 * n : 4 * n].tolist()
        else:
            inp.target_position = out[:n].tolist()
            inp.target_velocity = out[n : 2 * n].tolist()
            inp.target_acceleration = out[2 * n : 3 * n].tolist()
        a[2][:] = out[n : 2 * n]
        post.args[0][:] = out[:n]
        post.args[1][:] = out[n : 2 * n]
        try:
            result = self._otg.update(inp, self._out)
        except ruckig.RuckigError as exc:
            first = (str(exc).strip().splitlines() or ["RuckigError"])[0]
            raise SolverError(self._state_message(first)) from None
        if result != ruckig.Result.Working and result != ruckig.Result.Finished:
            raise SolverError(self._state_message(str(result)))
        o = self._out
        o.pass_to_input(inp)
        self.position[:] = o.new_position
        self._fresh = False
        self.ticks += 1
        self.t = self.ticks * self.dt
        self._account()
        return self.position

    def _account(self) -> None:
        # Post inputs: the last accepted target (0, 1), the setpoint (2, which
        # is self.position itself) and the running sums (3).
        post = self._post
        post()
        acc = post.args[3]
        acc[:] = post.res[0]
        self._k += 1
        if self._k >= self._window_ticks:
            sev, svv, see = acc[0], acc[1], acc[2]
            if svv >= self._min_vv:
                lag = float(sev / svv)
                self.windows.append(LagWindow(self.t, lag, math.sqrt(see / (self._k * self.n))))
                self._lag_n += 1
                self._lag_sum += lag
                self._lag_max = max(self._lag_max, lag)
            acc[0:3] = 0.0
            self._k = 0

    # ------------------------------------------------------------- inspection
    def state(self) -> tuple[Array, Array, Array]:
        """Copies of the setpoint [rad], its velocity [rad/s] and acceleration [rad/s^2]."""
        return self.position.copy(), self.velocity, self.acceleration

    def reset(self, position: Array) -> None:
        """Restart at rest at ``position`` (n,) [rad]; lag statistics are kept."""
        p = np.asarray(position, float)
        if p.shape != (self.n,) or not np.all(np.isfinite(p)):
            raise ConfigError("MotorSmoother", "position", p.tolist(),
                              f"{self.n} finite angles [rad]")
        inp = self._inp
        zeros = [0.0] * self.n
        inp.current_position = p.tolist()
        inp.current_velocity = zeros
        inp.current_acceleration = zeros
        inp.target_position = p.tolist()
        inp.target_velocity = zeros
        inp.target_acceleration = zeros
        self.position[:] = p
        self._pre.args[2][:] = 0.0
        self._post.args[0][:] = p
        self._post.args[1][:] = 0.0
        self._fresh = True  # no previous target velocity to difference
        self._otg.reset()

    def lag_summary(self) -> dict[str, float | int]:
        """How far the smoothed command trails the target.

        Returns:
            ``lag_mean_s`` and ``lag_max_s`` over the windows with motion
            (NaN if none), ``windows``, ``error_rms_rad`` and
            ``error_max_rad`` of target - smoothed over every tick, and the
            ``rejected`` target count.
        """
        n = self._lag_n
        acc = self._post.args[3]
        ticks = self.ticks
        return {
            "lag_mean_s": self._lag_sum / n if n else math.nan,
            "lag_max_s": self._lag_max if n else math.nan,
            "windows": n,
            "error_rms_rad": math.sqrt(acc[4] / (ticks * self.n)) if ticks else math.nan,
            "error_max_rad": float(acc[3]),
            "rejected": self.rejected,
        }

    def _state_message(self, why: str) -> str:
        inp = self._inp

        def fmt(v: Sequence[float] | Array) -> str:
            return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

        return (
            f"ruckig ({self.interface} interface) failed at t = {self.t:.6f} s: {why}; "
            f"current position {fmt(inp.current_position)} rad, velocity "
            f"{fmt(inp.current_velocity)} rad/s, acceleration "
            f"{fmt(inp.current_acceleration)} rad/s^2; target position "
            f"{fmt(self._post.args[0])} rad, velocity {fmt(self._post.args[1])} rad/s; "
            f"ruckig target position {fmt(inp.target_position)} rad, velocity "
            f"{fmt(inp.target_velocity)} rad/s, acceleration "
            f"{fmt(inp.target_acceleration)} rad/s^2; limits v "
            f"{fmt(self.max_velocity)}, a {fmt(self.max_acceleration)}, "
            f"j {fmt(self.max_jerk)}"
        )
