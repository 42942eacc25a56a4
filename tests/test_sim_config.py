"""Setup files: built-ins load, user files inherit, malformed files name file and field."""

from pathlib import Path

import numpy as np
import pytest

from microhook.sim.config import (
    BUILTIN_SETUPS,
    CALIBRATED_CONTACT_TOLERANCE,
    SetupError,
    load_needle,
    load_setup,
    to_dict,
)
from microhook.sim.env import HookingEnv
from microhook.sim.scene import sample_scene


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


def test_every_builtin_setup_has_the_calibrated_contact():
    for name in BUILTIN_SETUPS:
        fme = load_setup(name).fme
        assert fme.contact_model == "thresholds"
        assert fme.contact_tolerance == CALIBRATED_CONTACT_TOLERANCE == 1.75


def test_a_named_contact_replaces_the_setups(tmp_path: Path):
    assert load_setup("new_fme", contact="strict").fme.contact_tolerance == 1.0
    assert load_setup("standard", contact="mechanics").fme.contact_model == "mechanics"
    # The same from a setup file, with the file's own fme fields on top of it.
    path = tmp_path / "strict.yaml"
    path.write_text("inherits: standard\ncontact: strict\nfme:\n  max_drag_um: 30\n")
    fme = load_setup(path).fme
    assert (fme.contact_model, fme.contact_tolerance, fme.max_drag_um) == ("thresholds", 1.0, 30)
    child = tmp_path / "child.yaml"
    child.write_text(f"inherits: {path}\nname: child\n")
    assert load_setup(child).fme.contact_tolerance == 1.0
    env = HookingEnv("standard", contact="strict")
    assert env.setup.fme.contact_tolerance == 1.0
    assert HookingEnv(load_setup("standard"), contact="strict").setup.fme.contact_tolerance == 1.0


def test_an_unknown_contact_names_the_field_and_the_choices(tmp_path: Path):
    with pytest.raises(SetupError, match=r"--contact: expected one of \['calibrated'"):
        load_setup("standard", contact="loose")
    path = tmp_path / "bad.yaml"
    path.write_text("inherits: standard\ncontact: loose\n")
    with pytest.raises(SetupError, match=r"bad.yaml: field 'contact': expected one of"):
        load_setup(path)


def test_setups_draw_independent_scenes_from_one_seed_and_paired_ones_share_them():
    seed = 105_000
    scenes = {name: sample_scene(load_setup(name), seed) for name in BUILTIN_SETUPS}
    loops = {tuple(np.round(s.loop_center_R, 3)) for s in scenes.values()}
    starts = {tuple(s.tip_start_R) for s in scenes.values()}
    assert len(loops) == len(starts) == len(BUILTIN_SETUPS)
    # Reproducible, and the same draws in every setup when paired (New Angle's holder and
    # Hard Position's blocks aside, the looks share their geometry).
    again = sample_scene(load_setup("new_background"), seed)
    assert np.array_equal(again.loop_center_R, scenes["new_background"].loop_center_R)
    paired = [
        sample_scene(load_setup(name), seed, paired=True)
        for name in ("standard", "new_background", "new_fme")
    ]
    assert len({tuple(s.tip_start_R) for s in paired}) == 1
    assert len({tuple(np.round(s.loop_center_R, 6)) for s in paired}) == 1
    env = HookingEnv("new_angle", paired=True)
    _, info = env.reset(seed=seed)
    assert info["scene_entropy"] == (seed,)
