"""The simulated robot: the MuJoCo plant behind :class:`hardware.interface.Robot`.

Lockstep: each :meth:`SimRobot.write` clamps the setpoints to the stroke,
hands them to the tendon drive (motor servos, backlash, tendon friction:
:mod:`hardware.sim.motors`) and advances the plant by one control period
(``substeps`` MuJoCo steps, the drive stepped before each). The samples of
that period are returned by the next :meth:`SimRobot.read`:

- IMU samples at the IMU rate: the MuJoCo gyro and accelerometer of each IMU
  site (true values, in the IMU frame), through the IMU error model. A sample
  is stamped with the time at which MuJoCo evaluated the sensors, the start of
  the step that computed it.
- The motor encoder angles after the last step (quantized shaft angles).
- Motion-capture captures (noisy tip and disk poses) due in the period.

:meth:`SimRobot.truth` gives the exact current poses for metrics. A diverging
plant (NaN or huge state) raises :class:`~hardware.errors.SimulationError`
naming the time; every frame returned before it is valid and no NaN is ever
returned. Payloads (:meth:`SimRobot.set_payload`) and pushes
(:meth:`SimRobot.push`, through ``xfrc_applied``) change the loads at run
time.

Cost: the write/read hot path allocates only the returned command, the frame
and its encoder array; MuJoCo's arrays are read through views bound once.
MuJoCo's spatial tendons cost about half of a step (``mj_tendon`` builds each
segment's Jacobian over every dof of the chain); where it is exact (no cable
damping, no MuJoCo tendon frictionloss) the plant steps the model without
them and applies the same tendon forces, compiled
(:class:`~hardware.sim.motors.TendonForces`), between ``mj_step1`` and
``mj_step2``: the same trajectory to rounding, about 2x faster.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from hardware.description import RobotDescription
from hardware.errors import ConfigError, SimulationError
from hardware.interface import Robot
from hardware.messages import GroundTruth, ImuSample, MotorCommand, Pose, SensorFrame
from hardware.sim.config import SimConfig, load_sim_config
from hardware.sim.imu_model import ImuModel
from hardware.sim.mocap import MotionCapture
from hardware.sim.model import _TINY_MASS, PlantModel, build_robot
from hardware.sim.motors import TendonDrive, TendonForces, supported

Array = NDArray[np.float64]

#: |qvel|^2 beyond which the plant is taken as diverged [rad^2/s^2].
_HUGE = 1e12


@dataclass(frozen=True)
class Push:
    """A force on a disk for a while.

    Attributes:
        disk: Disk index, base to tip (as ``Kinematics.disks``) [-].
        force: Force in the base frame, applied at the disk centre [N].
        start: Start time [s].
        duration: Duration [s].
    """

    disk: int
    force: tuple[float, float, float]
    start: float
    duration: float


class SimRobot(Robot):
    """The MuJoCo plant as a robot.

    Args:
        desc: The robot description.
        sim_config: Plant configuration (default: ``config/sim.toml``).
        seed: Seed of every random quantity (IMU parts and noise, motion
            capture noise) [-].
        native_tendons: True steps MuJoCo's own spatial tendons and
            actuators; False (or None, the default, where it is exact and a
            C compiler is there) steps the model without them and applies
            the same tendon forces from :class:`~hardware.sim.motors.TendonForces`
            between ``mj_step1`` and ``mj_step2``, about 2x faster.

    Raises:
        ConfigError: If the model or the configuration is invalid.
    """

    lockstep = True

    def __init__(self, desc: RobotDescription, sim_config: SimConfig | None = None,
                 seed: int = 0, native_tendons: bool | None = None) -> None:
        super().__init__(desc)
        self.cfg = sim_config if sim_config is not None else load_sim_config()
        self.seed = seed
        self.plant: PlantModel = build_robot(desc, self.cfg)
        full = self.plant.model
        bare = self.plant.bare_model
        self.tendons: TendonForces | None = None
        if native_tendons is not True and bare is not None and supported(full):
            bd = mujoco.MjData(bare)
            ctrl = np.zeros(full.nu)
            try:
                tf = TendonForces(full, self.plant.tendon_paths, bd.site_xpos, bd.xmat,
                                  bd.xanchor, ctrl, bd.qfrc_applied,
                                  native=native_tendons is None)
            except ValueError:  # a routing the kernel does not cover: MuJoCo's tendons
                tf = None
            if tf is not None and (tf.compiled or native_tendons is False):
                self.tendons = tf
        #: The stepped MuJoCo model: the robot's, or the same without its tendons.
        self.model: mujoco.MjModel = full if self.tendons is None or bare is None else bare
        integ = self.cfg.integration
        self._dt = integ.timestep
        self._substeps = integ.substeps
        imu_period = 1.0 / self.cfg.imu.rate_hz
        every = imu_period / self._dt
        if abs(every - round(every)) > 1e-6 or round(every) < 1:
            raise ConfigError(self.cfg.source, "imu.rate_hz", self.cfg.imu.rate_hz,
                              f"a rate whose period is a whole number of timesteps "
                              f"(integration.timestep = {self._dt:g} s)")
        self._imu_every = int(round(every))
        if self.tendons is None:
            self.data = d = mujoco.MjData(self.model)
            length, ctrl, self._force = d.ten_length, d.ctrl, d.actuator_force
        else:
            self.data = d = bd
            length, ctrl, self._force = self.tendons.length, ctrl, self.tendons.force
        tc, ms = self.cfg.tendons, self.cfg.motors
        #: Motors, backlash, encoders and tendon friction (bound to the tendon
        #: lengths and actuator controls: MuJoCo's, or those of self.tendons).
        self.motors = TendonDrive(desc.motors, ms.servo_bandwidth, self._dt,
                                  self.plant.winding, self.plant.rest_ctrl,
                                  self.plant.tendon_stiffness, self.plant.stick_stiffness,
                                  tc.frictionloss, length, ctrl, d.qvel,
                                  ms.backlash, ms.quantize_encoder)
        # preallocated views into MuJoCo's arrays (valid for the life of self.data)
        self._qvel = d.qvel
        n = desc.n_imus
        g0, a0 = self.plant.gyro_adr, self.plant.acc_adr
        self._gyro = d.sensordata[g0 : g0 + 3 * n].reshape(n, 3)
        self._acc = d.sensordata[a0 : a0 + 3 * n].reshape(n, 3)
        self._xfrc = d.xfrc_applied
        self._shape = (desc.n_motors,)
        self._stroke = desc.motors.stroke
        self._unclamped = (False,) * desc.n_motors
        ids = self.plant.disk_bodies
        if list(ids) != list(range(ids[0], ids[-1] + 1)):
            raise SimulationError("internal: disk bodies must be consecutive in the model")
        self._disk_rows = slice(ids[0], ids[-1] + 1)
        self._pushes: list[tuple[int, Array, float, float]] = []
        self._diverged: float | None = None
        self._payload = self.cfg.loads.payload
        self.connected = False

    # ----------------------------------------------------------------- life cycle
    def connect(self) -> None:
        """Reset the plant straight at rest, pretensioned, and settle it; t = 0 after."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        imu_seq, mocap_seq = np.random.SeedSequence(self.seed).spawn(2)
        self.imu = ImuModel(self.cfg.imu, self.desc.n_imus, np.random.default_rng(imu_seq))
        self.mocap = MotionCapture(self.cfg.mocap, np.random.default_rng(mocap_seq))
        self.imu.bind(self._gyro, self._acc)
        self.mocap.bind(d.xpos, d.xquat, d.xmat, self.plant.disk_bodies, self.plant.tool_offset)
        self._pushes.clear()
        self._diverged = None
        self._imu_buf: list[ImuSample] = []
        self._truth_buf: list[GroundTruth] = []
        self.set_payload(self._payload)
        mujoco.mj_forward(m, d)
        if self.tendons is not None:
            self.tendons.evaluate()  # the lengths at rest, for the drive's reset
        self.motors.reset()
        n_settle = int(round(self.cfg.integration.settle_time / self._dt))
        for _ in range(n_settle):
            self.motors.step()
            self._physics_step(m, d)
        self._check(0.0)
        d.time = 0.0
        self._steps = 0
        self.connected = True

    def close(self) -> None:
        """Hold the motors where they are (nothing to release). Safe to call twice."""
        self.connected = False

    # ----------------------------------------------------------------- I/O
    def read(self) -> SensorFrame:
        """Everything measured since the previous read.

        Raises:
            SimulationError: If the plant diverged, or before ``connect``.
        """
        if not self.connected or self._diverged is not None:
            self._require()
        frame = SensorFrame(self.data.time, tuple(self._imu_buf), self.motors.encoder(),
                            tuple(self._truth_buf))
        self._imu_buf.clear()
        self._truth_buf.clear()
        return frame

    def write(self, cmd: MotorCommand) -> MotorCommand:
        """Apply setpoints and advance the plant by one control period.

        Args:
            cmd: Motor setpoints [rad].

        Returns:
            The command applied, clamped to the stroke, with ``clamped`` flags.

        Raises:
            TdcrError: If the command holds NaN/inf or has the wrong size.
            SimulationError: If the plant diverges (the time is named).
        """
        if not self.connected or self._diverged is not None:
            self._require()
        applied = self._clamp(cmd)
        self.motors.set_target(applied.angles)
        m, d = self.model, self.data
        imu, mocap = self.imu, self.mocap
        step_drive = self.motors.step
        qvel_sq = self.motors.qvel_sq
        tf = self.tendons
        tendon_forces = tf.evaluate if tf is not None else None
        for _ in range(self._substeps):
            step_drive()
            t = d.time
            # the drive measured |qvel|^2 of the state about to be stepped: every
            # sample of this step comes from a checked state (or is NaN, which
            # the IMU model refuses)
            if not qvel_sq[0] < _HUGE:  # also catches NaN
                self._check(t)
            if self._pushes:
                self._apply_pushes(t)
            if tendon_forces is None:
                mujoco.mj_step(m, d)
            else:  # as mj_step, the tendon forces computed at the new positions
                mujoco.mj_step1(m, d)
                tendon_forces()
                mujoco.mj_step2(m, d)
            self._steps += 1
            if self._steps % self._imu_every == 0:
                try:
                    self._imu_buf.extend(imu.sample_bound(t))
                except SimulationError:  # NaN accelerations of a diverging step
                    self._check(t, force=True)
            if mocap.due(t):
                self._truth_buf.append(mocap.capture_bound(t))
        return applied

    # ----------------------------------------------------------------- extras
    @property
    def time(self) -> float:
        """Plant time [s]."""
        return float(self.data.time)

    @property
    def true_imu_bias(self) -> Array:
        """Current total gyro bias of every IMU (n, 3) [rad/s]."""
        self._require(io=False)
        return self.imu.true_gyro_bias

    @property
    def payload(self) -> float:
        """Tip payload [kg]."""
        return self._payload

    def tendon_tensions(self) -> Array:
        """Tension of every tendon (0 when slack) [N]."""
        return -np.asarray(self._force, dtype=float)

    def set_payload(self, kg: float) -> None:
        """Change the tip payload (at run time).

        Args:
            kg: Payload mass [kg], a solid sphere of ``loads.payload_radius``.

        Raises:
            SimulationError: If ``kg`` is negative or not finite.
        """
        if not (math.isfinite(kg) and kg >= 0.0):
            raise SimulationError(f"payload must be a finite mass >= 0 kg, got {kg!r}")
        m = self.model
        b = self.plant.payload_body
        new = max(kg, _TINY_MASS)
        delta = new - float(m.body_mass[b])
        m.body_mass[b] = new
        m.body_inertia[b] = max(0.4 * new * self.cfg.loads.payload_radius**2, _TINY_MASS)
        while True:  # keep the subtree masses consistent (used by mj_comPos)
            m.body_subtreemass[b] += delta
            if b == 0:
                break
            b = int(m.body_parentid[b])
        self._payload = kg

    def push(self, disk: int, force_n: Array | tuple[float, float, float], start_s: float,
             duration_s: float) -> Push:
        """Schedule a force on a disk.

        Args:
            disk: Disk index, base to tip [-].
            force_n: Force (3,) in the base frame, at the disk centre [N].
            start_s: Start time [s].
            duration_s: Duration [s].

        Returns:
            The scheduled push.

        Raises:
            SimulationError: On a bad disk index, force or time.
        """
        n = len(self.plant.disk_bodies)
        if not 0 <= disk < n:
            raise SimulationError(f"push: disk {disk} out of range 0..{n - 1}")
        f = np.asarray(force_n, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise SimulationError(f"push: force must be 3 finite numbers [N], got {force_n!r}")
        if not (math.isfinite(start_s) and math.isfinite(duration_s) and duration_s > 0.0):
            raise SimulationError(
                f"push: start {start_s!r} s and duration {duration_s!r} s must be finite, "
                "duration > 0")
        self._pushes.append((self.plant.disk_bodies[disk], f, start_s, start_s + duration_s))
        return Push(disk, (float(f[0]), float(f[1]), float(f[2])), start_s, duration_s)

    def truth(self) -> GroundTruth:
        """Exact current tip and disk poses in the base frame (for metrics).

        Raises:
            SimulationError: If the current state is not finite (a diverged plant).
        """
        self._require(io=False)
        self._check(float(self.data.time))
        mujoco.mj_kinematics(self.model, self.data)
        tip, disks = self._poses()
        return GroundTruth(float(self.data.time), tip, disks)

    # ----------------------------------------------------------------- internals
    def _physics_step(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        if self.tendons is None:
            mujoco.mj_step(m, d)
        else:
            mujoco.mj_step1(m, d)
            self.tendons.evaluate()
            mujoco.mj_step2(m, d)

    def _require(self, io: bool = True) -> None:
        if self._diverged is not None:
            raise SimulationError(
                f"the plant diverged at t = {self._diverged:.4f} s (NaN or huge state); "
                "the data read before that time is valid, the run must stop")
        if not (self.connected if io else hasattr(self, "imu")):
            raise SimulationError("SimRobot is not connected: call connect() first")

    def _check(self, t: float, force: bool = False) -> None:
        # a NaN position makes the next velocities NaN: checking qvel is enough
        v2 = float(self._qvel.dot(self._qvel))
        if force or not (math.isfinite(v2) and v2 < _HUGE):
            self._diverged = t
            raise SimulationError(
                f"the plant diverged at t = {t:.4f} s (NaN or huge state, |qvel|^2 = {v2:.3g});"
                " the data read before that time is valid, the run must stop")

    def _clamp(self, cmd: MotorCommand) -> MotorCommand:
        # Robot.clamp costs ~10 us; a command inside the stroke (the usual case)
        # takes this equivalent fast path, anything else (NaN, inf, wrong size,
        # outside the stroke) goes through Robot.clamp.
        a = cmd.angles
        if type(a) is np.ndarray and a.shape == self._shape and a.dtype == np.float64:
            v = a.tolist()
            tot = sum(v)
            s = self._stroke
            if tot - tot == 0.0 and max(v) <= s and min(v) >= -s:  # finite, inside
                return MotorCommand(cmd.t, a.copy(), self._unclamped)
        return self.clamp(cmd)

    def _apply_pushes(self, t: float) -> None:
        d = self.data
        keep = []
        for body, f, t0, t1 in self._pushes:
            self._xfrc[body, :] = 0.0
            if t1 > t:
                keep.append((body, f, t0, t1))
        for body, f, t0, _t1 in keep:
            if t >= t0:
                # xfrc_applied acts at the body's centre of mass: add the moment
                # that moves it to the disk centre.
                r = d.xpos[body] - d.xipos[body]
                self._xfrc[body, :3] += f
                self._xfrc[body, 3] += r[1] * f[2] - r[2] * f[1]
                self._xfrc[body, 4] += r[2] * f[0] - r[0] * f[2]
                self._xfrc[body, 5] += r[0] * f[1] - r[1] * f[0]
        self._pushes[:] = keep

    def _poses(self) -> tuple[Pose, tuple[Pose, ...]]:
        d = self.data
        rows = self._disk_rows
        new = tuple.__new__  # Pose is a NamedTuple: build it without its __new__ wrapper
        disks = tuple([new(Pose, (tuple(p), tuple(q)))
                       for p, q in zip(d.xpos[rows].tolist(), d.xquat[rows].tolist(),
                                       strict=True)])
        off = self.plant.tool_offset
        if off == 0.0:
            return disks[-1], disks
        mat = d.xmat[rows.stop - 1]
        p = disks[-1].position
        tip = Pose((p[0] + mat[2] * off, p[1] + mat[5] * off, p[2] + mat[8] * off),
                   disks[-1].quat)
        return tip, disks
