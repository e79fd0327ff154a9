"""Shared fixtures: the reference robot and variants of it."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from hardware.description import DEFAULT_ROBOT, RobotDescription, description_from_dict

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"


def robot_dict() -> dict[str, Any]:
    """The reference robot as a raw TOML table (a fresh copy)."""
    with DEFAULT_ROBOT.open("rb") as fh:
        return copy.deepcopy(tomllib.load(fh))


def make_robot(n_sections: int = 3, tendons: int = 4, actuation: str = "push_pull",
               **section_overrides: Any) -> RobotDescription:
    """A variant of the reference robot with n sections of ``tendons`` tendons."""
    d = robot_dict()
    base = d["sections"][0]
    secs = []
    for i in range(n_sections):
        s = dict(base)
        s.update(tendons=tendons, actuation=actuation, routing_offset=0.3 * i)
        s.update(section_overrides)
        secs.append(s)
    d["sections"] = secs
    return description_from_dict(d, "<test>")


@pytest.fixture(scope="session")
def desc() -> RobotDescription:
    from hardware.description import load_description

    return load_description()
