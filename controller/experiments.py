"""Experiment files: loading, ``--set`` overrides, and strict validation.

An experiment is a TOML file under ``config/experiments/`` (or any path). Every
key is checked; unknown keys are errors that name the file (or ``--set``), the
key, the value and what is allowed. Keys (SI units):

```
name = "track_circle"            # run name (default: the file stem)
description = "..."
duration = 40.0                  # [s] after calibration; default: the reference's
seed = 0
robot = "robot.toml"             # relative to config/ (or absolute)
sim = "sim.toml"

[controller]
feedback = "fused"               # fused (ours) | paper | tdcr | tendon (open loop)
rate_hz = 1000.0                 # control rate [Hz]
calibration_s = 1.0              # straight static window for IMU calibration [s]
settle_s = 0.0                   # extra hold after calibration [s]
friction_compensation = true     # wind against the modelled tendon friction
feedback_cutoff_hz = 1.0         # [Hz] low-pass on the feedback's correction q_hat - q_cmd
                                 # (0 = raw). A tip payload swings at ~3 Hz; the paper EKF
                                 # reads that swing's acceleration as tilt, and fed back
                                 # raw it closes an unstable loop (measured: docs/control.md)

[ik]                             # see controller.ik
position_weight = 1000.0         # [1/m]
attitude_weight = 0.0            # [1/rad]; attitude references use 100 when 0
position_gain = 3.0              # closed-loop gain K [1/s]; with the 1 Hz feedback filter
                                 # (K = 4 still stable at 0.2 kg, K = 2 with a 4 Hz filter is not)
attitude_gain = 1.0              # [1/s]
posture_weight = 0.1             # [1/rad] pull toward the straight pose (redundancy)
posture_gain = 1.0               # [1/s]
damping = 1e-4                   # lambda on |dq|^2
cone_facets = 16
q_rate_max = 2.0                 # [rad/s] per bending-vector entry
jacobian_at = "command"          # estimate | command: where the task Jacobians are taken

[smoothing]
enabled = true                   # ruckig on the motor commands (limits from robot.toml)
gain = 20.0                      # [1/s] position correction of the velocity interface

[reference]                      # see trajectories.config (type = circle | spiral | ...)

[payload]
mass_kg = 0.0                    # [kg] at the tip

[estimators.fused]               # noise model of the fused estimator (estimation.fused.FusedParams)
sigma_acc = 0.1                  # [m/s^2] per sample; any FusedParams field, SI units

[[pushes]]                       # zero or more
disk = 10                        # disk index, base to tip
force = [2.0, 0.0, 0.0]          # [N] in the base frame
start = 5.0                      # [s] after calibration
duration = 0.5                   # [s]

[metrics]
skip_s = 0.0                     # [s] of reference time excluded from tracking metrics
```
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from estimation.fused import FusedParams
from hardware.errors import ConfigError
from hardware.schema import Table, load_toml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
EXPERIMENT_DIR = CONFIG_DIR / "experiments"
FEEDBACKS = ("paper", "tdcr", "tendon", "fused")


@dataclass(frozen=True)
class ControllerConfig:
    """Loop settings.

    Attributes:
        feedback: Estimator whose state closes the loop.
        rate_hz: Control rate [Hz].
        calibration_s: Straight static window for the IMU calibration [s].
        settle_s: Hold after calibration before the reference starts [s].
        friction_compensation: Wind each motor against the modelled tendon
            friction (robot.toml ``[tendons] friction``) in its direction of motion.
        feedback_cutoff_hz: Corner of the low-pass on the feedback's correction
            q_hat - q_cmd [Hz] (two first-order stages); 0 feeds q_hat back raw.
    """

    feedback: str = "fused"
    rate_hz: float = 1000.0
    calibration_s: float = 1.0
    settle_s: float = 0.0
    friction_compensation: bool = True
    feedback_cutoff_hz: float = 1.0


@dataclass(frozen=True)
class IkConfig:
    """QP IK weights, gains and limits (see :mod:`controller.ik`).

    Attributes:
        position_weight: Tip-position task weight [1/m].
        attitude_weight: Tip roll/pitch task weight [1/rad].
        position_gain: Position feedback gain K [1/s].
        attitude_gain: Attitude feedback gain [1/s].
        posture_weight: Weight of the pull toward the straight pose [1/rad].
        posture_gain: Gain of that pull [1/s].
        damping: Regularisation lambda on |dq|^2 [-].
        cone_facets: Facets of the polygonal bend cone [-].
        q_rate_max: Rate limit of each bending-vector entry [rad/s].
        jacobian_at: ``estimate`` or ``command`` (see controller.ik).
    """

    position_weight: float = 1000.0
    attitude_weight: float = 0.0
    position_gain: float = 3.0
    attitude_gain: float = 1.0
    posture_weight: float = 0.1
    posture_gain: float = 1.0
    damping: float = 1e-4
    cone_facets: int = 16
    q_rate_max: float = 2.0
    jacobian_at: str = "command"


@dataclass(frozen=True)
class Push:
    """A force on one disk for a while.

    Attributes:
        disk: Disk index, base to tip [-].
        force: Force in the base frame [N].
        start: Start time after calibration [s].
        duration: How long it lasts [s].
    """

    disk: int
    force: tuple[float, float, float]
    start: float
    duration: float


@dataclass(frozen=True)
class Experiment:
    """A resolved, validated experiment.

    Attributes:
        name: Run name.
        description: Free text.
        source: File it came from.
        raw: The resolved table (overrides applied), written to the run dir.
        duration: Reference time to run after calibration [s], or None for the
            reference's own duration.
        seed: Random seed.
        robot_file: Robot description file.
        sim_file: Simulation config file.
        controller: Loop settings.
        ik: IK settings.
        smoothing: Whether ruckig smooths the motor commands.
        smoothing_gain: Position-correction gain of the smoother [1/s].
        reference: The raw ``[reference]`` table (parsed by trajectories.config).
        payload_kg: Tip payload [kg].
        pushes: Scheduled pushes.
        metrics_skip_s: Reference time excluded from tracking metrics [s].
        extra: Other validated tables for specialised experiments.
        fused_params: Noise model of the fused estimator (``[estimators.fused]``).
    """

    name: str
    description: str
    source: str
    raw: dict[str, Any]
    duration: float | None
    seed: int
    robot_file: Path
    sim_file: Path
    controller: ControllerConfig
    ik: IkConfig
    smoothing: bool
    smoothing_gain: float
    reference: dict[str, Any]
    payload_kg: float
    pushes: tuple[Push, ...] = ()
    metrics_skip_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    fused_params: FusedParams = field(default_factory=FusedParams)


def find_experiment(name_or_path: str) -> Path:
    """Resolve an experiment name under config/experiments/ or a path.

    Raises:
        ConfigError: If neither exists, listing the known experiments.
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p
    cand = EXPERIMENT_DIR / f"{name_or_path}.toml"
    if cand.exists():
        return cand
    known = sorted(x.stem for x in EXPERIMENT_DIR.glob("*.toml"))
    raise ConfigError("<command line>", "EXPERIMENT", name_or_path,
                      "a TOML path or one of: " + ", ".join(known))


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """Parse ``KEY=VALUE`` pairs; VALUE is a TOML value, else a plain string."""
    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError("--set", pair, pair, "KEY=VALUE with a dotted KEY")
        key, text = pair.split("=", 1)
        key = key.strip()
        if not key or any(not part for part in key.split(".")):
            raise ConfigError("--set", key, text, "a dotted key such as payload.mass_kg")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        out[key] = value
    return out


def apply_overrides(raw: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Return a copy of ``raw`` with dotted-key overrides applied."""
    data = copy.deepcopy(raw)
    for key, value in overrides.items():
        parts = key.split(".")
        node = data
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError("--set", key, value, f"'{part}' is a value, not a table")
            node = nxt
        node[parts[-1]] = value
    return data


def load_experiment(name_or_path: str, overrides: Sequence[str] = ()) -> Experiment:
    """Load, override and validate an experiment.

    Args:
        name_or_path: Name under config/experiments/ or a TOML path.
        overrides: ``KEY=VALUE`` strings, as given to ``--set``.

    Returns:
        The validated experiment.

    Raises:
        ConfigError: Naming the file (or ``--set``), key, value and allowed range.
    """
    path = find_experiment(name_or_path)
    ov = parse_overrides(overrides)
    raw = apply_overrides(load_toml(path), ov)
    try:
        return experiment_from_dict(raw, str(path), default_name=path.stem)
    except ConfigError as exc:
        if exc.key in ov or any(exc.key.startswith(k + ".") for k in ov):
            raise ConfigError("--set", exc.key, exc.value, exc.allowed) from None
        raise


def _config_file(t: Table, key: str, default: str) -> Path:
    name = t.string(key, default)
    p = Path(name)
    p = p if p.is_absolute() else CONFIG_DIR / p
    if not p.exists():
        raise t.error(key, name, f"an existing file (looked for {p})")
    return p


def experiment_from_dict(raw: dict[str, Any], source: str, default_name: str = "run") -> Experiment:
    """Validate a raw experiment table (see the module docstring for the keys)."""
    root = Table(raw, source)
    name = root.string("name", default_name)
    description = root.string("description", "")
    dur = root.number("duration", lo=0.0, lo_open=True) if root.has("duration") else None
    seed = root.integer("seed", 0, lo=0, hi=2**32 - 1)
    robot_file = _config_file(root, "robot", "robot.toml")
    sim_file = _config_file(root, "sim", "sim.toml")

    c = root.sub("controller")
    controller = ControllerConfig(
        feedback=c.string("feedback", "fused", choices=FEEDBACKS),
        rate_hz=c.number("rate_hz", 1000.0, lo=10.0, hi=10000.0),
        calibration_s=c.number("calibration_s", 1.0, lo=0.1, hi=60.0),
        settle_s=c.number("settle_s", 0.0, lo=0.0, hi=60.0),
        friction_compensation=c.boolean("friction_compensation", True),
        feedback_cutoff_hz=c.number("feedback_cutoff_hz", 1.0, lo=0.0, hi=1000.0),
    )
    c.finish()

    k = root.sub("ik")
    d = IkConfig()
    ik = IkConfig(
        position_weight=k.number("position_weight", d.position_weight, lo=0.0, hi=1e6),
        attitude_weight=k.number("attitude_weight", d.attitude_weight, lo=0.0, hi=1e6),
        position_gain=k.number("position_gain", d.position_gain, lo=0.0, hi=1e4),
        attitude_gain=k.number("attitude_gain", d.attitude_gain, lo=0.0, hi=1e4),
        posture_weight=k.number("posture_weight", d.posture_weight, lo=0.0, hi=1e6),
        posture_gain=k.number("posture_gain", d.posture_gain, lo=0.0, hi=1e4),
        damping=k.number("damping", d.damping, lo=0.0, hi=1e3),
        cone_facets=k.integer("cone_facets", d.cone_facets, lo=4, hi=64),
        q_rate_max=k.number("q_rate_max", d.q_rate_max, lo=0.0, hi=100.0, lo_open=True),
        jacobian_at=k.string("jacobian_at", d.jacobian_at, choices=("estimate", "command")),
    )
    k.finish()

    s = root.sub("smoothing")
    smoothing = s.boolean("enabled", True)
    smoothing_gain = s.number("gain", 20.0, lo=0.0, hi=1000.0, lo_open=True)
    s.finish()

    reference = root.sub("reference", required=True).data

    p = root.sub("payload")
    payload = p.number("mass_kg", 0.0, lo=0.0, hi=5.0)
    p.finish()

    pushes = []
    if root.has("pushes"):
        for t in root.tables("pushes"):
            pushes.append(
                Push(
                    disk=t.integer("disk", lo=0, hi=1000),
                    force=t.vector("force", 3),  # type: ignore[arg-type]
                    start=t.number("start", lo=0.0),
                    duration=t.number("duration", lo=0.0, lo_open=True, hi=600.0),
                )
            )
            t.finish()

    m = root.sub("metrics")
    skip = m.number("skip_s", 0.0, lo=0.0)
    m.finish()

    est = root.sub("estimators")
    fused_params = FusedParams.from_table(est.sub("fused"))
    est.finish()

    extra = {}
    for key in ("stages", "cycles", "faults", "bench"):
        if root.has(key):
            extra[key] = root._get(key, None)
    root.finish()
    return Experiment(
        name=name,
        description=description,
        source=source,
        raw=raw,
        duration=dur,
        seed=seed,
        robot_file=robot_file,
        sim_file=sim_file,
        controller=controller,
        ik=ik,
        smoothing=smoothing,
        smoothing_gain=smoothing_gain,
        reference=dict(reference),
        payload_kg=payload,
        pushes=tuple(pushes),
        metrics_skip_s=skip,
        extra=extra,
        fused_params=fused_params,
    )
