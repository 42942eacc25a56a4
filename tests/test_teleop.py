"""Keyboard teleoperation: scripted key names into the session core, and one run through
the pygame window with posted events under SDL's dummy video driver."""

from pathlib import Path

import numpy as np
import pytest

from microhook.data.episode import COMMAND_FRAME_CAMERA, COMMAND_FRAME_ROBOT, read_episode
from microhook.demo.teleop import (
    KEY_MAP,
    OPERATOR_STOP,
    STEP_SIZES_UM,
    TeleopSession,
    key_map_text,
    next_episode_path,
)
from microhook.robot.sim_rig import SimRig
from microhook.sim.contact import SUCCESS

DOCS = Path(__file__).resolve().parents[1] / "docs" / "teleop.md"


def hook_keys(session: TeleopSession) -> list[str]:
    """Keys an operator who knew the geometry would press to hook this scene: align in
    C's XY, approach along C's Z to the loop centre (the step size changed with the step
    keys as needed), then thread along R's Z at 20 um per press and save."""
    info = session.rig.info
    offset_C = session.rig.R_CR @ (info["loop_R"] - info["tip_R"])
    index = session.step_sizes_um.index(session.step_um)
    keys: list[str] = []

    def set_step(size: float) -> None:
        nonlocal index
        target = session.step_sizes_um.index(size)
        keys.extend(["=" if target > index else "-"] * abs(target - index))
        index = target

    axes = [("right", "left"), ("down", "up"), ("page down", "page up")]
    for axis, (plus, minus) in enumerate(axes):
        rest = abs(offset_C[axis])
        for size in reversed(session.step_sizes_um):
            presses = int(rest // size)
            if presses:
                set_step(size)
                keys += [plus if offset_C[axis] > 0 else minus] * presses
                rest -= presses * size
    set_step(20.0)
    return [*keys, *(["t"] * 10), "return"]


@pytest.fixture
def rig():
    return SimRig("standard")


def test_a_take_that_hooks_the_loop_is_saved_as_a_valid_episode(rig, tmp_path):
    (tmp_path / "episode_0004.h5").write_bytes(b"")  # an older take: new ones sort after
    session = TeleopSession(rig, tmp_path, first_seed=3)
    keys = hook_keys(session)
    messages = [session.handle_key(key) for key in keys]
    assert session.saved == [tmp_path / "episode_0005.h5"]
    assert "success" in messages[-1]
    # Threading presses after the simulator ended the take issue nothing.
    assert any(m.startswith("take ended") for m in messages)

    ep = read_episode(session.saved[0])
    assert ep.source == "teleop" and ep.success and ep.outcome == SUCCESS
    assert ep.seed == 3 and ep.setup == "standard"
    t_thr = int(np.flatnonzero(ep.threading)[0])
    assert np.all(ep.threading[:t_thr] == 0) and np.all(ep.threading[t_thr:] == 1)
    moves = ep.command[:-1]
    frames = ep.command_frame[:-1]
    assert np.all(frames[:t_thr] == COMMAND_FRAME_CAMERA)
    assert np.all(frames[t_thr:] == COMMAND_FRAME_ROBOT)
    np.testing.assert_allclose(moves[t_thr:], np.tile([0.0, 0.0, 20.0], (len(moves) - t_thr, 1)))
    # Every command is one step size along one axis, and the stage followed it.
    steps = np.abs(moves).max(axis=1)
    assert set(steps) <= set(STEP_SIZES_UM)
    assert np.all(np.count_nonzero(moves, axis=1) == 1)
    delta_R = np.where(frames[:, None] == COMMAND_FRAME_CAMERA, moves @ ep.R_CR, moves)
    np.testing.assert_allclose(np.diff(ep.position_R, axis=0), delta_R, atol=1.0)
    # One frame per executed move (their messages name the frame) plus the final frame.
    assert ep.n_frames == sum(m.startswith(("C ", "R ")) for m in messages) + 1


def test_discarded_take_saves_nothing_and_moves_on(rig, tmp_path):
    session = TeleopSession(rig, tmp_path, first_seed=5)
    start = rig.stage.position_R()
    for key in ["right", "right", "t"]:
        session.handle_key(key)
    assert session.cycle == 3 and session.threading
    assert "discarded" in session.handle_key("backspace")
    assert list(tmp_path.iterdir()) == []
    assert session.seed == 6 and session.cycle == 0 and not session.threading
    assert not np.array_equal(rig.stage.position_R(), start)  # the next scene
    assert "nothing to save" in session.handle_key("return")
    assert session.handle_key("escape") == "quit" and not session.running


def test_saving_before_the_end_records_an_operator_stop(rig, tmp_path):
    session = TeleopSession(rig, tmp_path)
    for key in ["-", "down", "page down", "l"]:
        session.handle_key(key)
    session.handle_key("return")
    ep = read_episode(session.saved[0])
    assert ep.outcome == OPERATOR_STOP and not ep.success
    np.testing.assert_array_equal(ep.threading, [0, 0, 1, 1])
    np.testing.assert_array_equal(ep.command_frame, [0, 0, 1, 0])
    np.testing.assert_allclose(ep.command[:3], [[0, 5, 0], [0, 0, 5], [5, 0, 0]])


def test_step_keys_walk_the_documented_increments(rig, tmp_path):
    session = TeleopSession(rig, tmp_path, initial_step_um=1.0)
    assert session.handle_key("-") == "step 1 um"  # clamped at the smallest
    sizes = [float(session.handle_key("=").split()[1]) for _ in STEP_SIZES_UM]
    assert sizes == [*STEP_SIZES_UM[1:], STEP_SIZES_UM[-1]]
    assert "not bound" in session.handle_key("f12")
    assert session.cycle == 0


def test_session_rejects_bad_settings(rig, tmp_path):
    with pytest.raises(ValueError, match="exceeds the stage"):
        TeleopSession(rig, tmp_path, step_sizes_um=(10.0, 200.0), initial_step_um=10.0)
    with pytest.raises(ValueError, match="initial_step_um"):
        TeleopSession(rig, tmp_path, initial_step_um=3.0)
    afile = tmp_path / "file"
    afile.write_text("")
    with pytest.raises(ValueError, match="not a directory"):
        TeleopSession(rig, afile)


def test_next_episode_path_numbers_after_the_highest(tmp_path):
    assert next_episode_path(tmp_path).name == "episode_0000.h5"
    for name in ["episode_0002.h5", "episode_0010.h5", "notes.txt", "episode_x.h5"]:
        (tmp_path / name).write_text("")
    assert next_episode_path(tmp_path).name == "episode_0011.h5"


def test_key_map_is_printed_and_documented():
    text = key_map_text()
    doc = DOCS.read_text()
    for key, binding in KEY_MAP.items():
        assert f"  {key} " in text
        assert f"`{key}`" in doc, f"docs/teleop.md does not document the key {key!r}"
        assert binding.help.split(":")[0].split(" (")[0] in doc
    assert all(f"{s:g}" in text for s in STEP_SIZES_UM)


def test_pygame_window_with_posted_key_events(rig, tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    from microhook.demo.teleop_window import PANEL_PX, TeleopWindow, import_pygame

    pg = import_pygame()
    session = TeleopSession(rig, tmp_path, first_seed=3)
    window = TeleopWindow(session, scale=2)
    window.draw()
    screen = pg.surfarray.array3d(window.screen).transpose(1, 0, 2)  # (W, H) -> (H, W)
    assert screen.shape == (2 * 384 + PANEL_PX, 2 * 384, 3)
    np.testing.assert_array_equal(screen[: 2 * 384 : 2, ::2], session.image)
    assert screen[2 * 384 :].max() > 100  # status text drawn in the band
    for name in [*hook_keys(session), "escape"]:
        pg.event.post(pg.event.Event(pg.KEYDOWN, key=pg.key.key_code(name)))
    window.run()
    assert not session.running
    assert [p.name for p in session.saved] == ["episode_0000.h5"]
    assert read_episode(session.saved[0]).success
