"""The scripted expert: its strategy's invariants and the slip model."""

import json

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from microhook.cli import main
from microhook.data.episode import read_episode
from microhook.demo.collect import NeedleVariation, command_to_camera, run_expert
from microhook.demo.expert import ExpertConfig, ScriptedExpert, judged_defocus_um
from microhook.sim.config import NeedleConfig, load_setup
from microhook.sim.env import HookingEnv
from microhook.sim.scene import sample_scene


def _expert(config: ExpertConfig, seed: int = 0) -> ScriptedExpert:
    env = HookingEnv("standard", needle="demo")
    env.reset(seed=seed)
    return ScriptedExpert(config, env.R_CR, env.setup.optics, seed)


@pytest.mark.parametrize("seed", [5000, 5001])
def test_expert_hooks_the_loop_with_monotone_depth_and_flag(seed):
    env = HookingEnv("standard", needle="demo")
    episode = run_expert(env, seed)
    assert episode.outcome == "success"
    # The threading flag switches on once and stays on.
    flips = np.flatnonzero(np.diff(episode.threading.astype(int)))
    assert len(flips) == 1 and episode.threading[-1] == 1
    # Depth along C's Z never decreases (no palpation), up to the stage's 1 um rounding.
    depth_C = (episode.position_R @ env.R_CR.T)[:, 2]
    assert np.all(np.diff(depth_C) > -1.5)


def test_slips_press_one_axis_by_whole_steps():
    expert = _expert(ExpertConfig(slip_probability=1.0, slip_steps=(1, 3)))
    for _ in range(50):
        move = expert._slip(10.0)
        assert np.count_nonzero(move) == 1
        assert np.abs(move).max() in (10.0, 20.0, 30.0)


def test_no_slips_when_their_probability_is_zero():
    expert = _expert(ExpertConfig(slip_probability=0.0))
    assert not any(np.any(expert._slip(10.0)) for _ in range(50))


def test_slips_show_up_as_in_plane_moves_while_approaching():
    """With a slip every cycle, approach commands carry in-plane moves even when the
    tip is judged aligned; without slips an aligned approach moves along C's Z only."""
    env = HookingEnv("standard", needle="demo")
    _, info = env.reset(seed=3)
    loop_C = env.R_CR @ info["loop_R"]
    tip_C = loop_C + np.array([0.0, 0.0, -600.0])  # aligned, 600 um above the loop
    _, info = env.reset(seed=3, options={"tip_R": env.R_CR.T @ tip_C})
    quiet = ScriptedExpert(
        ExpertConfig(slip_probability=0.0, position_noise_px=0.0, blur_noise_gain=0.0),
        env.R_CR,
        env.setup.optics,
        0,
    )
    slipping = ScriptedExpert(
        ExpertConfig(slip_probability=1.0, position_noise_px=0.0, blur_noise_gain=0.0),
        env.R_CR,
        env.setup.optics,
        0,
    )
    quiet_cmd = quiet.act(info)
    slip_cmd = slipping.act(info)
    assert quiet_cmd.stage == slip_cmd.stage == 2
    assert np.all(quiet_cmd.delta[:2] == 0.0) and quiet_cmd.delta[2] > 0
    assert np.count_nonzero(slip_cmd.delta[:2]) == 1


@example(1.3839696715374587e-06)  # once read as 0.0, 1.4e-6 off
@given(st.floats(min_value=0.0, max_value=3000.0))
def test_an_exact_blur_judgement_reads_the_true_defocus(defocus):
    optics = HookingEnv("standard", needle="demo").setup.optics
    # Near focus the inversion subtracts the diffraction spot's variance (8.8 um^2) from
    # a variance that exceeds it by less than float64 resolves there: up to 1.5e-6 um
    # off for a defocus of a few pm (measured over 40000 values), so 1e-5 um, not 1e-6.
    assert judged_defocus_um(defocus, optics, 0.0) == pytest.approx(defocus, abs=1e-5)
    assert judged_defocus_um(-defocus, optics, 0.0) == pytest.approx(defocus, abs=1e-5)


def test_the_blur_judgement_cannot_place_a_tip_inside_the_depth_of_field():
    """A 10 % misjudged blur width: far from focus the defocus is off by about 10 %, but
    near focus, where the PSF is diffraction-limited, the same error spans 0 to ~80 um."""
    optics = HookingEnv("standard", needle="demo").setup.optics
    far = [judged_defocus_um(1000.0, optics, e) for e in (-0.1, 0.1)]
    assert 880 < far[0] < 910 and 1090 < far[1] < 1120
    near = [judged_defocus_um(30.0, optics, e) for e in (-0.1, 0.1)]
    assert near[0] == 0.0 and 70 < near[1] < 85
    assert judged_defocus_um(60.0, optics, 0.1) > judged_defocus_um(60.0, optics, 0.05)


def _perfect_eyes(**fields) -> ExpertConfig:
    return ExpertConfig(position_noise_px=0.0, blur_noise_gain=0.0, loop_noise_px=0.0, **fields)


def test_the_aim_point_is_drawn_per_take_within_its_spread():
    env = HookingEnv("standard", needle="demo")
    _, info = env.reset(seed=3)
    config = _perfect_eyes(aim_offset_um=-6.0, aim_spread_um=4.0)
    aims = []
    for seed in range(40):
        centred = ScriptedExpert(_perfect_eyes(), env.R_CR, env.setup.optics, 0)
        expert = ScriptedExpert(config, env.R_CR, env.setup.optics, seed)
        aims.append(expert.aim_v_um)
        # The operator steers the tip to the aim point: the error it sees moves along v only.
        expert.act(info), centred.act(info)
        shift = expert.last_seen["error_xy"] - centred.last_seen["error_xy"]
        np.testing.assert_allclose(shift, [0.0, expert.aim_v_um], atol=1e-9)
    assert min(aims) >= -10.0 and max(aims) <= -2.0
    assert np.std(aims) > 1.0
    assert ScriptedExpert(config, env.R_CR, env.setup.optics, 7).aim_v_um == aims[7]


def test_without_a_spread_the_takes_replay_bit_for_bit():
    """A zero spread draws nothing, so demonstrations collected before the spread
    existed come out the same."""
    env = HookingEnv("standard", needle="demo", max_cycles=30)
    plain = run_expert(env, 11)
    explicit = run_expert(env, 11, ExpertConfig(aim_spread_um=0.0))
    np.testing.assert_array_equal(plain.command, explicit.command)
    assert (
        ScriptedExpert(ExpertConfig(aim_offset_um=-3.0), env.R_CR, env.setup.optics, 0).aim_v_um
        == -3.0
    )


def _first_contact_depth(aim_um: float, seed: int = 5000) -> float:
    """Depth of the tip past the loop centre along C's Z at the first contact."""
    env = HookingEnv("standard", needle="demo")
    _, info = env.reset(seed=seed)
    expert = ScriptedExpert(ExpertConfig(aim_offset_um=aim_um), env.R_CR, env.setup.optics, seed)
    while not info["contact"]:
        command = expert.act(info)
        _, _, terminated, truncated, info = env.step(command_to_camera(env, command))
        assert not (terminated or truncated), info["outcome"]
    return float((env.R_CR @ (info["tip_R"] - info["loop_R"]))[2])


def test_aiming_at_the_near_rim_meets_the_far_rim_deeper():
    """Why the aim spread varies the contact depth: the tilted loop's far rim is met
    later the nearer to the near rim the tip enters."""
    assert _first_contact_depth(-8.0) > _first_contact_depth(4.0) + 5.0


def test_collect_takes_operator_overrides_and_records_them(tmp_path, capsys):
    out = tmp_path / "demos"
    assert main(["collect", "--episodes", "1", "--out", str(out), "--set", "aim_spread_um=3"]) == 0
    report = json.loads((out / "collection.json").read_text())
    assert report["expert"]["aim_spread_um"] == 3.0
    assert report["expert"]["aim_offset_um"] == ExpertConfig().aim_offset_um
    assert report["saved"] == 1 and (out / report["files"][0]).exists()

    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "x"), "--set", "aim=3"]) == 2
    assert "aim_spread_um" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("spread", [-1.0, float("nan")])
def test_a_negative_aim_spread_is_refused(spread):
    with pytest.raises(ValueError, match="'aim_spread_um': expected a half-width >= 0"):
        ExpertConfig(aim_spread_um=spread)


WIDE = NeedleVariation(
    size_spread=0.15, absorbance_range=(0.9, 0.97), specular_range=(0.2, 0.6), tint_spread=0.08
)


@given(seed=st.integers(0, 2**31 - 1), spread=st.floats(0.0, 0.5))
def test_a_varied_needle_stays_within_its_ranges_and_follows_its_seed(seed, spread):
    base = NeedleConfig()
    variation = NeedleVariation(size_spread=spread, absorbance_range=(0.9, 0.97), tint_spread=0.1)
    needle = variation.draw(base, seed)
    assert needle == variation.draw(base, seed)
    assert needle.name == f"demo~{seed}"
    for name in ("body_diameter_um", "tip_length_um", "point_length_um"):
        ratio = getattr(needle, name) / getattr(base, name)
        assert 1.0 - spread - 1e-12 <= ratio <= 1.0 + spread + 1e-12
    assert needle.tip_diameter_um <= min(29.9, needle.body_diameter_um)
    assert needle.tip_diameter_um >= base.tip_diameter_um * (1.0 - spread) - 1e-12
    assert needle.point_length_um <= needle.tip_length_um
    assert 0.9 <= needle.absorbance <= 0.97
    assert needle.specular == base.specular
    assert all(0.9 * c <= t <= c for c, t in zip(base.color, needle.color, strict=True))


def test_takes_get_different_needles_but_the_same_scenes():
    base = NeedleConfig()
    assert NeedleVariation().draw(base, 3) is base
    first, second = WIDE.draw(base, 3), WIDE.draw(base, 4)
    assert first.tip_diameter_um != second.tip_diameter_um
    setup = load_setup("standard")
    varied, plain = sample_scene(setup, 3, first), sample_scene(setup, 3, base)
    np.testing.assert_array_equal(varied.loop_center_R, plain.loop_center_R)
    np.testing.assert_array_equal(varied.tip_start_R, plain.tip_start_R)


@pytest.mark.parametrize(
    "field, value",
    [
        ("size_spread", 1.0),
        ("size_spread", float("nan")),
        ("tint_spread", -0.1),
        ("absorbance_range", (0.97, 0.9)),
        ("specular_range", (0.2, 0.4, 0.6)),
    ],
)
def test_a_bad_needle_variation_is_refused(field, value):
    with pytest.raises(ValueError, match=field):
        NeedleVariation(**{field: value})


def test_collect_varies_the_needle_per_take_and_records_how(tmp_path, capsys):
    out = tmp_path / "demos"
    args = ["collect", "--episodes", "2", "--out", str(out), "--vary-needle", "size_spread=0.1",
            "--vary-needle", "specular_range=[0.2,0.6]"]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "collection.json").read_text())
    assert report["needle_variation"]["size_spread"] == 0.1
    assert report["needle_variation"]["specular_range"] == [0.2, 0.6]
    needles = [
        json.loads(read_episode(out / name, images=False).needle_config) for name in report["files"]
    ]
    assert needles[0]["name"].startswith("demo~") and needles[0] != needles[1]
    assert all(0.2 <= needle["specular"] <= 0.6 for needle in needles)

    bad = ["collect", "--episodes", "1", "--out", str(tmp_path / "x"), "--vary-needle"]
    assert main([*bad, "size_spread=1.5"]) == 2
    assert "size_spread" in capsys.readouterr().err
    assert main([*bad, "spread=0.1"]) == 2
    assert "--vary-needle 'spread=0.1'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
