"""Workspace from the bend limits: closed forms for one section, figures, CLI."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import tomli_w
from matplotlib import image

from controller import workspace
from controller.cli import main
from estimation.kinematics import Kinematics
from hardware.description import DEFAULT_ROBOT, description_from_dict, load_description
from hardware.errors import ConfigError
from hardware.schema import load_toml

REF = load_toml(DEFAULT_ROBOT)


def robot(sections: int = 3, max_bend: float | None = None, length: float | None = None,
          tool_offset: float = 0.0) -> dict:
    d = copy.deepcopy(REF)
    d["sections"] = d["sections"][:sections]
    d["robot"]["tool_offset"] = tool_offset
    for s in d["sections"]:
        if max_bend is not None:
            s["max_bend"] = max_bend
        if length is not None:
            s["length"] = length
    return d


def test_reference_robot_reach_is_its_length_and_tips_stay_inside():
    desc = load_description()
    ws = workspace.compute_workspace(desc, 2000)
    assert ws.reach == pytest.approx(desc.total_length, abs=1e-12)  # the straight pose
    assert ws.max_height == pytest.approx(desc.total_length, abs=1e-12)
    for tips in (ws.plane_tips, ws.cloud_tips):
        assert (np.linalg.norm(tips, axis=1) <= desc.total_length + 1e-12).all()
    np.testing.assert_allclose(ws.plane_tips[:, 0], 0.0, atol=1e-15)
    # Bends beyond 180 deg in total: the tip can go below the base.
    assert ws.min_height < 0.0 < ws.lateral_reach < desc.total_length
    theta = np.hypot(ws.cloud_q[:, 0::2], ws.cloud_q[:, 1::2])
    lim = np.array([s.max_bend for s in desc.sections])
    assert (theta <= lim + 1e-12).all() and (theta.max(axis=0) > 0.95 * lim).all()
    assert ws.samples == 2000 + 27 + 2000


def test_a_straight_robot_reaches_its_length_only():
    desc = description_from_dict(robot(2, max_bend=1e-7, length=0.2, tool_offset=0.01))
    ws = workspace.compute_workspace(desc, 500)
    assert ws.reach == pytest.approx(0.41, abs=1e-12)
    assert ws.min_height == pytest.approx(0.41, abs=1e-9)
    assert ws.lateral_reach < 1e-6


@pytest.mark.parametrize("max_deg", [60.0, 90.0, 150.0])
def test_single_section_slice_lies_on_the_arc_family(max_deg):
    length = 0.15
    th_max = math.radians(max_deg)
    desc = description_from_dict(robot(1, max_bend=th_max, length=length))
    ws = workspace.compute_workspace(desc, 400)
    y, z = ws.plane_tips[:, 1], ws.plane_tips[:, 2]
    # A constant-curvature arc bent by theta ends at polar angle theta/2 from z,
    # at chord 2 L sin(theta/2) / theta.
    theta = 2.0 * np.arctan2(np.abs(y), z)
    chord = np.where(theta > 1e-9, 2.0 * length * np.sin(theta / 2) / np.maximum(theta, 1e-12),
                     length)
    np.testing.assert_allclose(np.hypot(y, z), chord, atol=1e-12)
    np.testing.assert_allclose(theta, np.abs(ws.plane_q[:, 1]), atol=1e-9)
    assert theta.max() == pytest.approx(th_max, abs=1e-12)
    # Extremes in closed form: lateral L (1 - cos) / theta grows up to ~133 deg,
    # height L sin(theta) / theta falls monotonically.
    lat_closed = length * (1 - math.cos(th_max)) / th_max
    assert ws.lateral_reach >= lat_closed - 1e-12
    assert ws.min_height == pytest.approx(length * math.sin(th_max) / th_max, abs=1e-12)
    if max_deg <= 130.0:
        assert ws.lateral_reach == pytest.approx(lat_closed, abs=1e-12)


def test_tip_positions_match_the_single_fk_across_chunks(monkeypatch):
    desc = load_description()
    kin = Kinematics(desc)
    monkeypatch.setattr(workspace, "_CHUNK", 7)
    q = workspace.cloud_configurations(desc, 23)
    tips = workspace.tip_positions(kin, q)
    for qi, p in zip(q, tips, strict=True):
        np.testing.assert_allclose(p, kin.tip(qi)[0], atol=1e-14)
    assert workspace.tip_positions(kin, np.zeros((0, 6))).shape == (0, 3)


@pytest.mark.parametrize("bad", [0, 99, 1_000_001, 2.5, True])
def test_bad_sample_counts_are_refused(bad):
    with pytest.raises(ConfigError, match="samples"):
        workspace.compute_workspace(load_description(), bad)


def test_cli_writes_png_and_json(tmp_path, capsys):
    rb = tmp_path / "robot.toml"
    rb.write_text(tomli_w.dumps(robot(2)))
    out, js = tmp_path / "ws", tmp_path / "sub" / "ws.json"
    assert main(["workspace", "--robot", str(rb), "--samples", "500", "--out", str(out),
                 "--json", str(js)]) == 0
    png = out / "workspace_yz.png"
    img = image.imread(png)
    assert img.shape[0] > 500 and img.shape[1] > 500
    assert 0.01 < (img[..., :3] < 0.9).any(axis=-1).mean() < 0.9
    fig = json.loads(js.read_text())
    assert fig["reach_mm"] == pytest.approx(300.0)
    assert fig["samples"] == 500 + 9 + 500
    assert fig["min_tip_height_mm"] < fig["max_tip_height_mm"] == pytest.approx(300.0)
    text = capsys.readouterr().out
    assert "lateral reach [mm]" in text and str(png) in text


def test_cli_bad_arguments_exit_2_with_a_clear_message(tmp_path, capsys):
    assert main(["workspace", "--samples", "5", "--out", str(tmp_path)]) == 2
    assert "'samples' = 5" in capsys.readouterr().err
    assert main(["workspace", "--robot", str(tmp_path / "none.toml"),
                 "--out", str(tmp_path)]) == 2
    assert "none.toml" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["workspace", "--samples", "many"])
    assert not (tmp_path / "workspace_yz.png").exists()
