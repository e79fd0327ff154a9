"""One experiment run, end to end: build, check, run, report.

``tdcr run`` and the tests call :func:`run_experiment`. A run writes
``runs/<UTC time>_<name>/`` with ``config.toml`` (the resolved experiment) and
``report.json``; an interrupted or failed run still writes its report, marked
``complete: false``.
"""

from __future__ import annotations

import datetime as _dt
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from tqdm import tqdm

from controller.estimators import ESTIMATORS
from controller.evaluation import Segment
from controller.experiments import Experiment
from controller.loop import ControlLoop, LoopResult
from controller.reachability import check_reachable
from controller.recording import SensorRecorder
from controller.report import build_report, peak_rss_mb, summary_table, write_report
from estimation.kinematics import Kinematics
from hardware.description import RobotDescription, load_description
from hardware.errors import ConfigError
from hardware.interface import Robot
from hardware.schema import Table
from trajectories.base import Reference
from trajectories.config import reference_from_table

BACKENDS = ("sim", "virtual", "serial")


@dataclass(frozen=True)
class RunOptions:
    """How to run an experiment.

    Attributes:
        backend: ``sim`` (default), ``virtual`` or ``serial``.
        duration: Override of the reference time to run [s].
        out: Parent folder of the run dir.
        json_path: Where to copy report.json, if anywhere.
        port: Serial port (``serial`` backend).
        baud: Baud rate (``serial`` backend).
        progress: Show a progress bar.
        quiet: Print no summary.
        telemetry: Write the rerun recording (``recording.rrd``).
        spawn: Also open a rerun viewer (bound to localhost).
        connect: Also stream to a running viewer at this URL or port.
    """

    backend: str = "sim"
    duration: float | None = None
    out: Path = Path("runs")
    json_path: Path | None = None
    port: str | None = None
    baud: int = 3_000_000
    progress: bool = True
    quiet: bool = False
    telemetry: bool = True
    spawn: bool = False
    connect: str | None = None


def make_run_dir(out: Path, name: str) -> Path:
    """Create ``out/<UTC time>_<name>/`` (unique)."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    d = out / f"{stamp}_{name}"
    i = 1
    while d.exists():
        d = out / f"{stamp}_{name}_{i}"
        i += 1
    d.mkdir(parents=True)
    return d


def make_robot(exp: Experiment, desc: RobotDescription, opts: RunOptions) -> Robot:
    """Build the robot backend of a run (not yet connected).

    ``sim`` is the MuJoCo plant in lockstep; ``virtual`` is the same plant behind
    the emulated bridge on a pseudo-terminal, reached through pyserial (with the
    experiment's ``[faults]``); ``serial`` is the bridge on ``opts.port``.
    """
    faults = exp.extra.get("faults")
    if opts.backend in ("sim", "serial") and faults is not None:
        raise ConfigError(exp.source, "faults", faults,
                          "no [faults] table with --backend sim or serial (the virtual "
                          "bridge injects them: --backend virtual)")
    if opts.backend == "sim":
        from hardware.sim.config import load_sim_config
        from hardware.sim.plant import SimRobot

        return SimRobot(desc, load_sim_config(exp.sim_file), seed=exp.seed)
    if opts.backend == "virtual":
        from hardware.sim.config import load_sim_config
        from hardware.virtual_bridge import VirtualRobot, parse_faults

        return VirtualRobot(desc, load_sim_config(exp.sim_file), seed=exp.seed,
                            faults=parse_faults(faults, exp.source), baud=opts.baud)
    if opts.backend == "serial":
        from hardware.serial_link import SerialRobot

        if not opts.port:
            raise ConfigError("--port", "port", opts.port,
                              "a serial port with --backend serial, e.g. --port /dev/ttyACM0 "
                              "('tdcr ports' lists them)")
        return SerialRobot(desc, opts.port, opts.baud)
    raise ConfigError("--backend", "backend", opts.backend, " | ".join(BACKENDS))


def build_reference(exp: Experiment, kin: Kinematics) -> Reference:
    """The experiment's reference, starting from the straight pose's tip."""
    start = kin.tip(np.zeros(kin.n_q))[0].tolist()
    return reference_from_table(Table(exp.reference, exp.source, "reference"),
                                start_position=start)


def build_segments(exp: Experiment) -> list[Segment]:
    """Stages (``[[stages]]``) or cycles (``[cycles]``) scored separately.

    A stage table has ``name``, ``start`` and ``end`` [s of reference time] and
    ``payload_kg`` (applied at its start on the sim; < 0 keeps the payload).
    ``[cycles]`` has ``count`` and ``period`` [s].
    """
    segs: list[Segment] = []
    if "stages" in exp.extra:
        root = Table({"stages": exp.extra["stages"]}, exp.source)
        for t in root.tables("stages"):
            segs.append(Segment(
                name=t.string("name"),
                start=t.number("start", lo=0.0),
                end=t.number("end", lo=0.0),
                payload_kg=t.number("payload_kg", -1.0, lo=-1.0, hi=5.0),
            ))
            t.finish()
    if "cycles" in exp.extra:
        c = Table(exp.extra["cycles"], exp.source, "cycles")
        count = c.integer("count", lo=1, hi=100000)
        period = c.number("period", lo=0.0, lo_open=True)
        offset = c.number("offset", 0.0, lo=0.0)
        c.finish()
        segs += [Segment(f"cycle {i + 1}", offset + i * period, offset + (i + 1) * period, -1.0)
                 for i in range(count)]
    return segs


def run_experiment(exp: Experiment, opts: RunOptions) -> tuple[dict[str, Any], Path]:
    """Run one experiment and write its run dir.

    Args:
        exp: The validated experiment.
        opts: Backend, duration and output options.

    Returns:
        (report, run_dir).

    Raises:
        TdcrError: Before anything moves, for a bad config or an unreachable
            reference; afterwards errors end the run and are reported in it.
    """
    desc = load_description(exp.robot_file)
    kin = Kinematics(desc)
    reference = build_reference(exp, kin)
    duration = opts.duration if opts.duration is not None else (
        exp.duration if exp.duration is not None else reference.duration)
    check_reachable(reference, kin, desc)
    run_dir = make_run_dir(opts.out, exp.name)
    (run_dir / "config.toml").write_text(tomli_w.dumps(_tomlable(exp.raw)))
    robot = make_robot(exp, desc, opts)
    recorder = SensorRecorder(run_dir, desc.n_imus, desc.n_motors,
                              meta={"rate_hz": exp.controller.rate_hz, "backend": opts.backend},
                              truth_disks=[j for j, d in enumerate(kin.disks) if d.is_end])
    tel: Any = None
    bar: Any = None
    res: LoopResult | None = None
    try:
        if opts.telemetry:
            from controller.telemetry import Telemetry

            tel = Telemetry(run_dir, kin, ESTIMATORS, rate_hz=exp.controller.rate_hz,
                            spawn=opts.spawn, connect=opts.connect, name=exp.name)
        robot.connect()
        loop = ControlLoop(exp, robot, kin, reference, build_segments(exp), recorder=recorder,
                           sink=TelemetrySink(tel) if tel is not None else None)
        if opts.progress and sys.stderr.isatty():
            bar = tqdm(total=100, desc=exp.name, unit="%", file=sys.stderr, leave=False)
        res = loop.run(duration, progress=_progress_cb(bar))
    finally:
        # Whatever happened, keep what was recorded.
        recorder.close()
        robot.close()
        if tel is not None:
            tel.close()
        if bar is not None:
            bar.close()
    extra: dict[str, Any] = {}
    if tel is not None and tel.ticks:
        extra["telemetry"] = {"us_per_tick": round(1e6 * tel.cost_s / tel.ticks, 3),
                              "recording": str(tel.path)}
        if tel.footer_error:
            extra["telemetry"]["footer_error"] = tel.footer_error
            print(f"warning: {tel.path} has no footer ({tel.footer_error}); the viewer opens "
                  f"it, 'rerun rrd migrate {tel.path}' adds it", file=sys.stderr)
    report = build_report(exp, opts.backend, run_dir, res, extra)
    write_report(report, run_dir / "report.json")
    save_trace(res, run_dir / "trace.npz")
    report["plots"] = [p.name for p in render_plots(run_dir)]
    # The peak again, now that the trace is saved and the plots are drawn.
    report["timing"]["peak_rss_mb"] = round(peak_rss_mb(), 4)
    write_report(report, run_dir / "report.json")
    if opts.json_path is not None:
        opts.json_path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / "report.json", opts.json_path)
    if not opts.quiet:
        print(summary_table(report))
        print(f"\nrun dir:   {run_dir}")
        rrd = run_dir / "recording.rrd"
        if rrd.exists():
            print(f"recording: {rrd}   (open it in the viewer: rerun {rrd})")
        if report["plots"]:
            print("plots:     " + ", ".join(str(run_dir / p) for p in report["plots"]))
    return report, run_dir


class TelemetrySink:
    """Feeds the rerun telemetry from the loop, after each write (off the timed part).

    Args:
        tel: The run's :class:`controller.telemetry.Telemetry`.
    """

    def __init__(self, tel: Any) -> None:
        self.tel = tel

    def __call__(self, loop: ControlLoop, frame: Any, applied: Any, tick_s: float) -> None:
        """Send one tick (and its motion-capture samples)."""
        ref = loop.last_ref
        ik = loop.last_ik
        self.tel.tick(
            loop.t_ref, loop.bank.q, loop.q_cmd,
            None if ref is None else ref.position,
            None if ref is None else ref.roll_pitch,
            frame.imu, applied.angles, frame.motor_angles,
            0 if ik is None else ik.code, 0.0 if ik is None else ik.solve_time_s, tick_s,
        )
        for gt in frame.truth:
            self.tel.truth(gt, gt.t - loop.t0)


def save_trace(res: LoopResult, path: Path) -> None:
    """Write the decimated plot series of a run (see controller.evaluation.Trace)."""
    a = res.trace.arrays()
    flat: dict[str, Any] = {k: v for k, v in a.items() if k not in ("est", "err")}
    for name, v in a["est"].items():
        flat[f"est_{name}"] = v
    for name, v in a["err"].items():
        flat[f"err_{name}"] = v
    np.savez_compressed(path, **flat)


def render_plots(run_dir: Path) -> list[Path]:
    """The run's PNG plots (empty if rendering is unavailable or fails)."""
    try:
        from controller.render import render_run
    except ImportError:
        return []
    try:
        return render_run(run_dir)
    except Exception as exc:  # noqa: BLE001 - a plot must never lose a run's report
        print(f"warning: plots not rendered: {exc}", file=sys.stderr)
        return []


def _progress_cb(bar: Any) -> Any:
    if bar is None:
        return None

    def cb(k: int, n: int) -> None:
        pct = int(100 * k / max(n, 1))
        if pct > bar.n:
            bar.update(pct - bar.n)

    return cb


def _tomlable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _tomlable(v) for k, v in x.items() if v is not None}
    if isinstance(x, (list, tuple)):
        return [_tomlable(v) for v in x]
    return x
