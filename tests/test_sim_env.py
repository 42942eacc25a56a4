"""The Gymnasium env: API, determinism, termination, the contact sheet CLI and bench."""

import json

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import microhook  # noqa: F401 - registers the env
from microhook.cli import main
from microhook.sim.contact import OUT_OF_VIEW, TIME_LIMIT


def test_env_passes_gymnasium_checker():
    env = gymnasium.make("microhook/Hooking-v0", setup="standard")
    check_env(env.unwrapped, skip_render_check=True)


def test_observation_and_info():
    env = gymnasium.make("microhook/Hooking-v0", setup="new_fme", needle="eval")
    obs, info = env.reset(seed=5)
    assert obs.shape == (384, 384, 3) and obs.dtype == np.uint8
    for key in ("tip_box", "loop_box", "tip_R", "loop_R", "tip_defocus_um", "position_R"):
        assert key in info
    assert env.unwrapped.scene.needle.config.name == "eval"


@pytest.mark.parametrize("setup", ["standard", "new_background"])
def test_same_setup_and_seed_give_identical_images(setup):
    frames = []
    for _ in range(2):
        env = gymnasium.make("microhook/Hooking-v0", setup=setup)
        obs, _ = env.reset(seed=11)
        seq = [obs]
        for _ in range(3):
            seq.append(env.step(np.array([5.0, -3.0, 10.0]))[0])
        frames.append(np.stack(seq))
    assert frames[0].tobytes() == frames[1].tobytes()
    other, _ = gymnasium.make("microhook/Hooking-v0", setup=setup).reset(seed=12)
    assert other.tobytes() != frames[0][0].tobytes()


def test_tip_leaving_the_view_fails():
    env = gymnasium.make("microhook/Hooking-v0")
    env.reset(seed=0)
    for _ in range(50):
        _, _, terminated, _, info = env.step(np.array([100.0, 0.0, 0.0]))
        if terminated:
            break
    assert info["outcome"] == OUT_OF_VIEW


def test_time_limit_truncates():
    env = gymnasium.make("microhook/Hooking-v0", max_cycles=3)
    env.reset(seed=0)
    results = [env.step(np.zeros(3)) for _ in range(3)]
    assert results[-1][3] and not results[-1][2]
    assert results[-1][4]["outcome"] == TIME_LIMIT


def test_commands_in_R_move_the_stage_along_R():
    env = gymnasium.make("microhook/Hooking-v0", action_frame="R")
    _, info = env.reset(seed=0)
    start = info["position_R"]
    _, _, _, _, info = env.step(np.array([0.0, 0.0, 7.4]))
    np.testing.assert_array_equal(info["position_R"] - start, [0.0, 0.0, 7.0])


def test_commands_in_C_are_rotated_and_quantised():
    env = gymnasium.make("microhook/Hooking-v0")
    _, info = env.reset(seed=0)
    start = info["position_R"]
    for _ in range(10):
        _, _, _, _, info = env.step(np.array([0.0, 0.0, 10.0]))
    moved = info["position_R"] - start
    # 100 um along C's Z is (0, 50, 86.6) um in {R}, read with 1 um resolution.
    np.testing.assert_allclose(moved, [0.0, 50.0, 87.0], atol=1.0)
    assert np.all(moved == np.round(moved))


def test_sim_show_writes_a_contact_sheet(tmp_path):
    out = tmp_path / "sheet.png"
    assert main(["sim", "show", "--setup", "new_angle", "--out", str(out)]) == 0
    import cv2

    image = cv2.imread(str(out))
    assert image.shape[0] == 384 and image.shape[1] == 384 * 7


def test_sim_show_bad_setup_is_a_clear_error(tmp_path, capsys):
    assert main(["sim", "show", "--setup", "nope", "--out", str(tmp_path / "x.png")]) == 2
    assert "no setup named 'nope'" in capsys.readouterr().err


def test_bench_sim_prints_json(capsys):
    assert main(["bench", "sim", "--json", "--repeats", "5"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["median_fps"] > 0 and result["threads"] == 1
