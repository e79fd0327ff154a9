"""Building references from TOML: every type, round trips, and errors that name the key."""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np
import pytest
import tomli_w

from hardware.errors import ConfigError
from hardware.schema import Table
from trajectories import (
    TYPES,
    Approach,
    AttitudeSequence,
    Circle,
    ReferenceSample,
    StaticPoses,
    Waypoints,
    durability_sequence,
    path_length,
    reference_from_table,
    with_approach,
)

STRAIGHT_TIP = (0.0, 0.0, 0.45)

EXAMPLES: dict[str, dict[str, Any]] = {
    "circle": {"type": "circle", "centre": [0.0, 0.0, 0.40], "size": 0.08, "period": 12.0,
               "repeats": 2, "normal": [0.0, 0.1, 1.0]},
    "spiral": {"type": "spiral", "centre": [0.0, 0.0, 0.38], "size": 0.08, "period": 6.0,
               "turns": 2.5, "inner_size": 0.01, "rise": 0.01},
    "figure8": {"type": "figure8", "centre": [0.0, 0.0, 0.40], "size": 0.08, "speed": 0.02,
                "aspect": 0.5, "start_angle": 0.5},
    "waypoints": {"type": "waypoints", "waypoints": [[0.04, 0, 0.40], [0, 0.04, 0.38],
                                                     [-0.04, 0, 0.41]], "period": 9.0,
                  "closed": True, "repeats": 2, "approach": 2.0},
    "spark": {"type": "spark", "centre": [0.0, 0.0, 0.40], "size": 0.08, "period": 18.0,
              "strokes": 6, "stop": 0.0},
    "attitude": {"type": "attitude", "sequence": "segments", "segments": [
        {"kind": "step", "duration": 4.0, "roll": 0.3, "transition": 1.0},
        {"kind": "sine", "duration": 4.0, "period": 2.0, "pitch_amplitude": 0.2},
        {"kind": "ramp", "duration": 2.0, "roll": 0.0, "pitch": 0.0},
        {"kind": "hold", "duration": 1.0}], "repeats": 2},
    "static": {"type": "static", "bends": [[0.3, 0.3, 0.3], [-0.5, 0.0, 0.5]], "hold": 4.0,
               "move": 2.0},
}



def _p(s: ReferenceSample) -> np.ndarray:
    assert s.position is not None
    return s.position





def _q(s: ReferenceSample) -> np.ndarray:
    assert s.q is not None
    return s.q


def _table(d: dict[str, Any]) -> Table:
    """The trajectory table as an experiment file would give it, through real TOML text."""
    text = tomli_w.dumps({"trajectory": d})
    return Table(tomllib.loads(text)["trajectory"], "exp.toml", "trajectory")


def _samples(ref: Any, n: int = 50) -> np.ndarray:
    out = []
    for t in np.linspace(0.0, ref.duration, n):
        s = ref.sample(float(t))
        out.append(np.concatenate([x for x in s[1:] if x is not None]))
    return np.array(out)


def test_every_type_has_an_example() -> None:
    assert set(EXAMPLES) == set(TYPES)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_every_type_builds_from_toml(name: str) -> None:
    ref = reference_from_table(_table(EXAMPLES[name]), start_position=STRAIGHT_TIP, n_q=6)
    assert ref.duration > 0.0
    assert np.all(np.isfinite(_samples(ref)))


def test_circle_round_trip_equals_the_direct_construction() -> None:
    ref = reference_from_table(_table(EXAMPLES["circle"]), start_position=STRAIGHT_TIP)
    direct = with_approach(Circle((0, 0, 0.40), (0, 0.1, 1.0), 0.08, 12.0, 2), STRAIGHT_TIP,
                           3.0, 1.0)
    assert isinstance(ref, Approach)
    assert ref.duration == pytest.approx(3.0 + 24.0 + 1.0)
    assert np.allclose(_samples(ref), _samples(direct), atol=1e-15)
    assert np.allclose(_p(ref.sample(0.0)), STRAIGHT_TIP)


def test_start_key_overrides_the_start_position_and_approach_zero_removes_it() -> None:
    d = dict(EXAMPLES["circle"], start=[0.0, 0.01, 0.44])
    ref = reference_from_table(_table(d), start_position=STRAIGHT_TIP)
    assert np.allclose(_p(ref.sample(0.0)), (0.0, 0.01, 0.44))
    d = dict(EXAMPLES["circle"], approach=0.0, stop=0.0)
    ref = reference_from_table(_table(d), start_position=STRAIGHT_TIP)
    assert isinstance(ref, Circle) and ref.duration == pytest.approx(24.0)


def test_speed_sets_the_period_from_the_path_length() -> None:
    d = dict(EXAMPLES["circle"], approach=0.0, stop=0.0, repeats=1)
    del d["period"]
    d["speed"] = 0.025
    ref = reference_from_table(_table(d))
    assert isinstance(ref, Circle)
    assert ref.period == pytest.approx(math.pi * 0.08 / 0.025, rel=1e-5)
    f8 = reference_from_table(_table(dict(EXAMPLES["figure8"], approach=0.0, stop=0.0)))
    assert path_length(f8) / f8.duration == pytest.approx(0.02, rel=1e-5)


def test_attitude_and_static_round_trip() -> None:
    dur = reference_from_table(_table({"type": "attitude", "sequence": "durability",
                                       "amplitude": 0.4, "repeats": 3}))
    assert isinstance(dur, AttitudeSequence)
    assert dur.duration == pytest.approx(270.0)
    assert np.allclose(_samples(dur), _samples(AttitudeSequence(durability_sequence(0.4),
                                                                repeats=3)))
    st = reference_from_table(_table(EXAMPLES["static"]), n_q=6)
    assert isinstance(st, StaticPoses) and st.kind == "configuration"
    assert st.duration == pytest.approx(2 * (2.0 + 4.0))
    assert np.allclose(_q(st.sample(0.0)), 0.0)  # from the straight pose
    assert np.allclose(_q(st.sample(2.0)), [0, 0.3, 0, 0.3, 0, 0.3], atol=1e-12)
    pos = reference_from_table(_table({"type": "static", "positions": [[0.02, 0, 0.43]],
                                       "hold": 3.0}), start_position=STRAIGHT_TIP)
    assert pos.kind == "position" and np.allclose(_p(pos.sample(0.0)), STRAIGHT_TIP)
    assert np.allclose(_p(pos.sample(3.5)), (0.02, 0, 0.43))


def test_waypoints_round_trip() -> None:
    ref = reference_from_table(_table(dict(EXAMPLES["waypoints"], approach=0.0, stop=0.0)))
    assert isinstance(ref, Waypoints)
    direct = Waypoints(EXAMPLES["waypoints"]["waypoints"], 9.0, True, 2)
    assert np.allclose(_samples(ref), _samples(direct), atol=1e-15)


@pytest.mark.parametrize("name,change,key,allowed", [
    ("circle", {"colour": "red"}, "trajectory.colour", "known keys"),
    ("circle", {"speed": 0.02}, "trajectory.speed", "not both"),
    ("circle", {"period": None}, "trajectory.period", "or a speed"),
    ("circle", {"size": -0.1}, "trajectory.size", "(0, 2]"),
    ("circle", {"centre": [0.0, 0.4]}, "trajectory.centre", "3 finite numbers"),
    ("circle", {"normal": [0.0, 0.0, 0.0]}, "trajectory.normal", "non-zero"),
    ("circle", {"repeats": 1.5}, "trajectory.repeats", "integer"),
    ("circle", {"type": "square"}, "trajectory.type", "circle | spiral"),
    ("spiral", {"inner_size": 0.09}, "trajectory.inner_size", "size"),
    ("waypoints", {"waypoints": [[0, 0, 0.4], [0.01, 0.4]]}, "trajectory.waypoints", "[x, y, z]"),
    ("waypoints", {"waypoints": [[0, 0, 0.4], [0, 0, 0.4], [0.01, 0, 0.4]]},
     "trajectory.waypoints", "coincide"),
    ("spark", {"strokes": 0}, "trajectory.strokes", "[1, 64]"),
    ("attitude", {"amplitude": 0.2}, "trajectory.amplitude", "durability"),
    ("static", {"positions": [[0, 0, 0.4]]}, "trajectory.bends", "exactly one"),
    ("static", {"bends": [[0.1, 0.2]]}, "trajectory.bends", "of 3"),
])
def test_errors_name_the_key(name: str, change: dict, key: str, allowed: str) -> None:
    d = dict(EXAMPLES[name])
    for k, v in change.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    with pytest.raises(ConfigError) as err:
        reference_from_table(_table(d), n_q=6)
    assert err.value.key == key
    assert err.value.source == "exp.toml"
    assert allowed in err.value.allowed
    assert key in str(err.value)


def test_errors_inside_segments_name_the_segment() -> None:
    d = dict(EXAMPLES["attitude"])
    d["segments"] = [dict(d["segments"][0]), {"kind": "sine", "duration": 2.0, "roll": 0.1,
                                              "period": 1.0}]
    with pytest.raises(ConfigError) as err:
        reference_from_table(_table(d))
    assert err.value.key == "trajectory.segments[1].roll"
    d["segments"] = [{"kind": "jump", "duration": 1.0}]
    with pytest.raises(ConfigError, match=r"segments\[0\]\.kind"):
        reference_from_table(_table(d))


def test_attitude_repeats_of_an_open_sequence_are_refused() -> None:
    d = {"type": "attitude", "segments": [{"kind": "step", "duration": 2.0, "roll": 0.2}],
         "repeats": 2}
    with pytest.raises(ConfigError, match="would jump") as err:
        reference_from_table(_table(d))
    assert err.value.key == "trajectory.repeats"
