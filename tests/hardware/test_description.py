import math

import pytest

from hardware.description import description_from_dict, load_description
from hardware.errors import ConfigError
from tests.conftest import make_robot, robot_dict


def test_reference_robot_loads_in_si():
    d = load_description()
    assert d.n_sections == 3 and d.n_q == 6 and d.n_motors == 6 and d.n_imus == 3
    assert d.total_length == pytest.approx(0.45)
    assert [round(math.degrees(s.max_bend), 1) for s in d.sections] == [82.5, 88.5, 90.5]
    assert d.backbone.rod_bending_stiffness == pytest.approx(75e9 * math.pi * 0.0006**4 / 4)
    assert d.gravity_in_base == (0.0, 0.0, -9.81)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("tendons,act", [(3, "independent"), (4, "push_pull"), (6, "push_pull")])
def test_any_section_and_tendon_count(n, tendons, act):
    d = make_robot(n, tendons, act)
    assert d.n_sections == n
    assert d.n_motors == n * (tendons // 2 if act == "push_pull" else tendons)
    assert len(d.sections[0].tendon_angles) == tendons


def _bad(mutate):
    d = robot_dict()
    mutate(d)
    with pytest.raises(ConfigError) as exc:
        description_from_dict(d, "robot.toml")
    return str(exc.value)


def test_unknown_key_is_an_error_naming_it():
    msg = _bad(lambda d: d["robot"].__setitem__("colour", "red"))
    assert "robot.toml" in msg and "robot.colour" in msg and "known keys" in msg


def test_out_of_range_value_names_file_key_value_and_range():
    msg = _bad(lambda d: d["sections"][1].__setitem__("max_bend", 4.0))
    assert "robot.toml" in msg and "sections[1].max_bend" in msg and "4.0" in msg
    assert "(0, 3.14159]" in msg


def test_missing_key_wrong_type_and_counts():
    assert "backbone.rod_radius" in _bad(lambda d: d["backbone"].pop("rod_radius"))
    assert "sections[0].tendons" in _bad(lambda d: d["sections"][0].__setitem__("tendons", 2))
    assert "even number" in _bad(lambda d: d["sections"][0].__setitem__("tendons", 5))
    assert "1 to 5" in _bad(lambda d: d.__setitem__("sections", d["sections"] * 2))
    assert "upright | hanging | horizontal" in _bad(
        lambda d: d["robot"].__setitem__("mounting", "sideways"))
    assert "a number" in _bad(lambda d: d["motors"].__setitem__("stroke", "big"))


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml"):
        load_description(tmp_path / "nope.toml")


def test_bad_toml_syntax(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text("[robot\nname=1")
    with pytest.raises(ConfigError, match="valid TOML"):
        load_description(p)
