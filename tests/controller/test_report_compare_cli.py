"""``tdcr report`` and ``tdcr compare`` on synthetic run dirs."""

from __future__ import annotations

import json

import pytest

from controller.cli import main
from controller.cli.compare import compare_rows
from controller.render import load_report
from tests.controller.test_render import make_run


def test_report_renders_and_prints_the_summary(tmp_path, capsys):
    d = make_run(tmp_path, "payload")
    (d / "errors_box.png").write_bytes(b"stale")
    assert main(["report", str(d)]) == 0
    out = capsys.readouterr().out
    assert "experiment syn_payload" in out and "estimation (estimate vs truth)" in out
    assert "3 figures written" in out
    for name in ("errors_box.png", "trajectory.png", "error_vs_payload.png"):
        assert f"  {name}" in out
        assert (d / name).stat().st_size > 10_000  # re-drawn over the stale file


def test_report_missing_files_exit_2_naming_them(tmp_path, capsys):
    d = make_run(tmp_path, "position")
    (d / "trace.npz").unlink()
    assert main(["report", str(d)]) == 2
    captured = capsys.readouterr()
    assert "experiment syn_position" in captured.out  # the summary still comes first
    assert f"tdcr report: error: {d}: no trace.npz" in captured.err
    (d / "report.json").unlink()
    assert main(["report", str(d)]) == 2
    assert f"{d}: no report.json" in capsys.readouterr().err


def test_compare_table_has_one_column_per_run(tmp_path, capsys):
    a = make_run(tmp_path, "position", name="circle")
    b = make_run(tmp_path, "attitude", duration=12.0, name="tilt", backend="virtual",
                 complete=False, stop_reason="watchdog", payload_kg=0.2,
                 health={"qp_failures": 4, "watchdog_trips": 1, "extra_counter": 9})
    js = tmp_path / "out" / "cmp.json"
    assert main(["compare", str(a), str(b), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    lines = {ln.split("  ")[0].strip(): ln.split() for ln in out.splitlines() if ln.strip()}
    assert lines["run"][-2:] == [a.name, b.name]
    assert lines["experiment"][-2:] == ["circle", "tilt"]
    assert lines["backend"][-2:] == ["sim", "virtual"]
    assert lines["complete"][-2:] == ["yes", "no"]
    assert lines["stop reason"][-2:] == ["-", "watchdog"]
    assert lines["payload [kg]"][-2:] == ["0.000", "0.200"]
    assert lines["tracking tip RMSE [mm]"][-2:] == ["3.20", "-"]
    assert lines["tracking roll RMS [deg]"][-2:] == ["-", "0.80"]
    assert lines["control tip RMSE (est. vs ref) [mm]"][-2:] == ["1.10", "-"]
    assert lines["fused tip RMSE vs truth [mm]"][-2:] == ["4.00", "4.00"]
    assert lines["tick p99 [us]"][-2:] == ["290.00", "290.00"]
    assert lines["health: qp_failures"][-2:] == ["0", "4"]
    assert lines["health: extra_counter"][-2:] == ["-", "9"]
    assert "control roll RMS (est. vs ref) [deg]" not in lines  # no run has it
    table = json.loads(js.read_text())
    assert table["runs"] == [str(a), str(b)]
    m = table["metrics"]
    assert m["estimation.tendon.tip_rmse_mm"]["values"] == [30.0, 30.0]
    assert m["complete"]["values"] == [True, False]
    assert m["health.extra_counter"]["values"] == [None, 9]
    assert m["tracking.tip_max_mm"]["label"] == "tracking tip max [mm]"


def test_compare_rows_follow_the_estimator_order(tmp_path):
    d = make_run(tmp_path, "position")
    rep = load_report(d)
    rep["estimation"] = {"zeta": rep["estimation"]["fused"], **rep["estimation"]}
    keys = [r.key for r in compare_rows([rep])]
    est = [k.split(".")[1] for k in keys if k.startswith("estimation.")]
    assert est == ["tendon", "paper", "tdcr", "fused", "zeta"]


def test_compare_same_dir_names_use_paths(tmp_path, capsys):
    a = make_run(tmp_path / "x", "position", name="same")
    b = make_run(tmp_path / "y", "position", name="same")
    assert main(["compare", str(a), str(b)]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert str(a) in header and str(b) in header


@pytest.mark.parametrize("breakage", ["missing", "bad_json", "missing_key"])
def test_compare_names_the_dir_of_a_bad_report(tmp_path, capsys, breakage):
    good = make_run(tmp_path, "position", name="good")
    bad = make_run(tmp_path, "position", name="bad")
    rep = bad / "report.json"
    if breakage == "missing":
        rep.unlink()
    elif breakage == "bad_json":
        rep.write_text('{"experiment": ')
    else:
        data = json.loads(rep.read_text())
        del data["timing"]
        rep.write_text(json.dumps(data))
    assert main(["compare", str(good), str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and str(good) not in err
    assert {"missing": "no report.json", "bad_json": "not valid JSON",
            "missing_key": "key 'timing' is missing"}[breakage] in err
