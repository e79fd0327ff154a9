import pytest

from controller.experiments import (
    apply_overrides,
    find_experiment,
    load_experiment,
    parse_overrides,
)
from hardware.errors import ConfigError

EXP = """
name = "demo"
duration = 5.0
[controller]
feedback = "paper"
[reference]
type = "circle"
size = 0.08
[payload]
mass_kg = 0.0
"""


@pytest.fixture
def exp_file(tmp_path):
    p = tmp_path / "demo.toml"
    p.write_text(EXP)
    return p


def test_loads_defaults_and_values(exp_file):
    e = load_experiment(str(exp_file))
    assert e.name == "demo" and e.duration == 5.0 and e.controller.feedback == "paper"
    assert e.controller.rate_hz == 1000.0 and e.smoothing and e.payload_kg == 0.0
    assert e.reference["type"] == "circle"


def test_set_overrides_typed_values_and_new_known_keys(exp_file):
    e = load_experiment(str(exp_file), ["payload.mass_kg=0.2", "controller.feedback=tendon",
                                        "ik.position_gain=5", "reference.size=0.1"])
    assert e.payload_kg == 0.2 and e.controller.feedback == "tendon"
    assert e.ik.position_gain == 5.0 and e.reference["size"] == 0.1
    assert e.raw["payload"]["mass_kg"] == 0.2


def test_set_unknown_key_is_an_error_naming_set(exp_file):
    with pytest.raises(ConfigError) as exc:
        load_experiment(str(exp_file), ["payload.mass=0.2"])
    msg = str(exc.value)
    assert msg.startswith("--set") and "payload.mass" in msg and "known keys" in msg


def test_set_bad_value_names_range(exp_file):
    with pytest.raises(ConfigError, match=r"--set: key 'controller.feedback' = 'pid'"):
        load_experiment(str(exp_file), ["controller.feedback=pid"])
    with pytest.raises(ConfigError, match=r"payload.mass_kg.*\[0, 5\]"):
        load_experiment(str(exp_file), ["payload.mass_kg=-1"])


def test_unknown_key_in_file_names_the_file(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text(EXP + "\n[metrics]\nskip = 1\n")
    with pytest.raises(ConfigError, match=r"x.toml: key 'metrics.skip'"):
        load_experiment(str(p))


def test_parse_overrides_and_malformed():
    assert parse_overrides(["a.b=1", "c=[1, 2]", "d=hello"]) == {"a.b": 1, "c": [1, 2],
                                                                  "d": "hello"}
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_overrides(["nokey"])
    with pytest.raises(ConfigError, match="is a value"):
        apply_overrides({"a": 1}, {"a.b": 2})


def test_unknown_experiment_lists_known():
    with pytest.raises(ConfigError, match="one of"):
        find_experiment("no_such_experiment")


def test_fused_noise_model_is_set_per_experiment_and_reaches_the_estimator(exp_file, desc):
    from controller.estimators import EstimatorBank
    from estimation.fused import FusedParams
    from estimation.kinematics import Kinematics

    e = load_experiment(str(exp_file), ["estimators.fused.sigma_acc=1.0",
                                        "estimators.fused.yaw_anchor=1"])
    assert e.fused_params == FusedParams(sigma_acc=1.0, yaw_anchor=1.0)
    assert load_experiment(str(exp_file)).fused_params == FusedParams()
    bank = EstimatorBank(desc, Kinematics(desc), 1000.0, "fused", e.fused_params)
    assert bank.fused.params.sigma_acc == 1.0
    with pytest.raises(ConfigError, match="sigma_bogus"):
        load_experiment(str(exp_file), ["estimators.fused.sigma_bogus=1"])
    with pytest.raises(ConfigError, match="sigma_acc"):
        load_experiment(str(exp_file), ["estimators.fused.sigma_acc=-1"])


def test_feedback_cutoff_is_validated(exp_file):
    assert load_experiment(str(exp_file)).controller.feedback_cutoff_hz == 1.0
    with pytest.raises(ConfigError, match="feedback_cutoff_hz"):
        load_experiment(str(exp_file), ["controller.feedback_cutoff_hz=-1"])
