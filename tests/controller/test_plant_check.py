import copy
import json

import tomli_w

from controller.cli import main
from tests.hardware.test_sim_model import ROBOT


def test_short_plant_check_writes_the_json_keys(tmp_path, capsys):
    d = copy.deepcopy(ROBOT)
    d["sections"] = d["sections"][:1]
    d["sections"][0]["mid_disks"] = 2
    robot = tmp_path / "robot.toml"
    robot.write_text(tomli_w.dumps(d))
    out = tmp_path / "check.json"
    rc = main(["plant-check", "--json", str(out), "--robot", str(robot), "--pcc-configs", "2",
               "--sorosim-shapes", "1", "--imu-seconds", "2", "--rtf-seconds", "0.2",
               "--settle", "0.3"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["pcc_agreement"]["median_tip_error_mm"] >= 0.0
    assert res["pcc_agreement"]["n_configurations"] == 2
    for rod in ("SpringSteelRodMuJoCo", "TPURodMuJoCo"):
        assert res["sorosim"][rod]["mean_tip_error_pct"] < 1.0
        assert res["sorosim"][rod]["n_shapes"] == 1
    sag = res["payload_sag"]
    assert [e["payload_kg"] for e in sag] == [0.0, 0.08, 0.18, 0.28, 0.38, 0.48]
    assert all({"payload_kg", "tip_sag_mm", "tendon_tip_error_mm"} <= set(e) for e in sag)
    assert sag[0]["tip_sag_mm"] == 0.0 and sag[-1]["tip_sag_mm"] > sag[1]["tip_sag_mm"] > 0.0
    for k in ("gyro_noise_density_ratio", "accel_noise_density_ratio",
              "gyro_bias_instability_ratio"):
        assert res["imu"][k] > 0.0
    assert res["real_time_factor"] == max(res["real_time"]["runs"]) > 0.0
    assert len(res["real_time"]["runs_gc_on"]) == 3
    study = res["timestep_study"]
    assert [e["timestep"] for e in study] == [0.00025, 0.0005, 0.001, 0.002]
    assert study[0]["tip_rms_diff_mm"] == 0.0
    table = capsys.readouterr().out
    assert "pcc_agreement.median_tip_error_mm" in table and "real_time_factor" in table
