"""Setup files: built-ins load, user files inherit, malformed files name file and field."""

from pathlib import Path

import pytest

from microhook.sim.config import (
    BUILTIN_SETUPS,
    SetupError,
    load_needle,
    load_setup,
    to_dict,
)


@pytest.mark.parametrize("name", BUILTIN_SETUPS)
def test_builtin_setups_load(name):
    setup = load_setup(name)
    assert setup.name == name
    assert to_dict(setup)["optics"]["um_per_px"] == 2.3


def test_setups_differ_where_the_paper_says():
    standard = load_setup("standard")
    assert load_setup("new_background").background.kind == "fabric"
    assert load_setup("new_angle").fme.holder_angle_deg == 20.0
    assert load_setup("hard_position").loop_region.mode == "blocks"
    new_fme = load_setup("new_fme").fme
    assert new_fme.thread_width_um != standard.fme.thread_width_um
    assert new_fme.thickness_um != standard.fme.thickness_um


def test_eval_needle_differs_from_the_demo_needle():
    demo, evaluation = load_needle("demo"), load_needle("eval")
    assert demo != evaluation
    assert evaluation.tip_diameter_um < 30.0


def test_user_setup_inherits_and_overrides(tmp_path: Path):
    path = tmp_path / "dim.yaml"
    path.write_text("inherits: new_angle\nname: dim\nillumination:\n  brightness: 0.4\n")
    setup = load_setup(path)
    assert setup.name == "dim"
    assert setup.illumination.brightness == 0.4
    assert setup.fme.holder_angle_deg == 20.0


@pytest.mark.parametrize(
    ("text", "field", "expected"),
    [
        ("fme:\n  loop_inner_diameter: 50\n", "fme.loop_inner_diameter", "unknown field"),
        ("fme:\n  thickness_um: thick\n", "fme.thickness_um", "expected a number"),
        ("optics:\n  numerical_aperture: -0.1\n", "optics.numerical_aperture", "> 0"),
        ("background:\n  kind: carpet\n", "background.kind", "expected one of"),
        ("fme:\n  color: [1, 0.5]\n", "fme.color", "list of 3"),
        ("needle: 3\n", "needle", "expected a mapping"),
        ("fme:\n  absorbance: 1.5\n", "fme.absorbance", "[0, 1]"),
        ("episode:\n  max_cycles: 10.5\n", "episode.max_cycles", "integer"),
    ],
)
def test_malformed_setup_names_file_and_field(tmp_path: Path, text, field, expected):
    path = tmp_path / "bad.yaml"
    path.write_text("inherits: standard\n" + text)
    with pytest.raises(SetupError) as err:
        load_setup(path)
    message = str(err.value)
    assert str(path) in message
    assert f"'{field}'" in message
    assert expected in message


def test_not_yaml_and_missing_file(tmp_path: Path):
    path = tmp_path / "broken.yaml"
    path.write_text("fme: [unclosed\n")
    with pytest.raises(SetupError, match=r"broken\.yaml"):
        load_setup(path)
    with pytest.raises(FileNotFoundError, match=r"nothere\.yaml"):
        load_setup(tmp_path / "nothere.yaml")
    with pytest.raises(FileNotFoundError, match="built-in name"):
        load_setup("no_such_setup")
