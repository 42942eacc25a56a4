"""Training targets: eq. 8 action chunks, eq. 6 progress labels, HLF stage labels."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from microhook.data.targets import (
    Stage,
    action_chunks,
    frames_from_switch,
    progress_labels,
    stage_labels,
)
from microhook.sim.geometry import rotation_camera_from_robot

C30, S30 = np.cos(np.pi / 6), np.sin(np.pi / 6)
# 30 deg about R's X; rows are C's axes in {R} (DESIGN: C's Z tilted 30 deg from R's Z).
R_CR_30 = np.array([[1.0, 0.0, 0.0], [0.0, C30, -S30], [0.0, S30, C30]])


def test_r_cr_30_matches_the_project_convention() -> None:
    np.testing.assert_allclose(R_CR_30, rotation_camera_from_robot(np.pi / 6), atol=1e-15)


def test_progress_signs_and_magnitudes_along_z() -> None:
    # Needle descends 100 um per cycle to P_thr = (0, 0, 300), then threads 30 um/cycle.
    z = np.array([0.0, 100.0, 200.0, 300.0, 330.0, 360.0])
    pos = np.stack([np.zeros(6), np.zeros(6), z], axis=1)
    thr = np.array([0, 0, 0, 1, 1, 1], np.uint8)
    p = progress_labels(pos, thr, rho=300.0)
    assert p.dtype == np.float32 and p.shape == (6,)
    np.testing.assert_allclose(p, [-1.0, -2 / 3, -1 / 3, 0.0, 0.1, 0.2], atol=1e-6)


def test_progress_uses_euclidean_distance_and_rho() -> None:
    # 3-4-5 triangle in {R}: distance 500 um, rho 250 -> |p| = 2.
    pos = np.array([[300.0, 0.0, -400.0], [0.0, 0.0, 0.0], [0.0, -30.0, 40.0]])
    thr = np.array([0, 1, 1], np.uint8)
    np.testing.assert_allclose(progress_labels(pos, thr, rho=250.0), [-2.0, 0.0, 0.2], atol=1e-6)


def test_progress_uses_first_threading_frame() -> None:
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10.0], [0.0, 0.0, 20.0]])
    p = progress_labels(pos, np.array([1, 1, 1], np.uint8))
    np.testing.assert_allclose(p, [0.0, 10 / 300, 20 / 300], atol=1e-6)


def test_progress_of_an_episode_that_never_threads_is_an_error() -> None:
    with pytest.raises(ValueError, match="never reached threading"):
        progress_labels(np.zeros((4, 3)), np.zeros(4, np.uint8))
    with pytest.raises(ValueError, match="never reached threading"):
        stage_labels(np.zeros((4, 3)), np.zeros(4, np.uint8))


def test_chunks_are_rotated_into_the_camera_frame() -> None:
    # Moving 10 um per cycle along R's Z is (0, -5, 8.66) um per cycle in {C}.
    pos = np.stack([np.zeros(5), np.zeros(5), 10.0 * np.arange(5)], axis=1)
    chunks, mask = action_chunks(pos, R_CR_30, k=2)
    step_c = np.array([0.0, -10 * S30, 10 * C30])
    assert chunks.dtype == np.float32 and chunks.shape == (5, 2, 3)
    np.testing.assert_allclose(chunks[0], [step_c, 2 * step_c], atol=1e-5)
    np.testing.assert_allclose(chunks[2], [step_c, 2 * step_c], atol=1e-5)
    # Along R's X nothing changes under a rotation about X.
    pos_x = np.stack([7.0 * np.arange(5), np.zeros(5), np.zeros(5)], axis=1)
    np.testing.assert_allclose(action_chunks(pos_x, R_CR_30, k=1)[0][0, 0], [7.0, 0, 0])
    assert mask.dtype == np.bool_


def test_chunks_pad_with_the_last_position_and_mask_false() -> None:
    pos = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0], [6.0, 0, 0]])
    chunks, mask = action_chunks(pos, np.eye(3), k=3)
    np.testing.assert_array_equal(
        mask,
        [[1, 1, 1], [1, 1, 0], [1, 0, 0], [0, 0, 0]],
    )
    np.testing.assert_allclose(chunks[:, :, 0], [[1, 3, 6], [2, 5, 5], [3, 3, 3], [0, 0, 0]])
    np.testing.assert_allclose(chunks[:, :, 1:], 0.0)


def test_chunks_reject_bad_shapes() -> None:
    with pytest.raises(ValueError, match="position_R"):
        action_chunks(np.zeros((4, 2)), np.eye(3))
    with pytest.raises(ValueError, match="R_CR"):
        action_chunks(np.zeros((4, 3)), np.eye(2))
    with pytest.raises(ValueError, match="k"):
        action_chunks(np.zeros((4, 3)), np.eye(3), k=0)


@settings(max_examples=40, deadline=None)
@given(
    pos=arrays(
        np.float64, st.tuples(st.integers(1, 30), st.just(3)), elements=st.integers(-3000, 3000)
    ),
    k=st.integers(1, 12),
    angle=st.floats(-np.pi, np.pi),
)
def test_chunks_match_eq8_elementwise(pos: np.ndarray, k: int, angle: float) -> None:
    r = rotation_camera_from_robot(angle)
    chunks, mask = action_chunks(pos, r, k)
    n = len(pos)
    for t in range(n):
        for i in range(1, k + 1):
            j = min(t + i, n - 1)
            np.testing.assert_allclose(chunks[t, i - 1], r @ (pos[j] - pos[t]), atol=1e-2)
            assert mask[t, i - 1] == (t + i < n)


def test_stage_labels_follow_the_distance_rule() -> None:
    # Approach from 1000 um above P_thr = (0, 0, 1000) in 100 um steps, then thread.
    z = np.array([0, 100, 200, 300, 400, 500, 600, 700, 800, 900, 1000, 1050, 1100], float)
    pos = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    thr = (z >= 1000).astype(np.uint8)
    labels = stage_labels(pos, thr, rho=300.0)  # fine within 450 um: z > 550
    assert labels.dtype == np.int64
    expected = [0] * 6 + [1] * 4 + [2] * 3
    np.testing.assert_array_equal(labels, expected)
    assert labels[-1] == Stage.THREADING


def test_stage_labels_never_go_back() -> None:
    # The distance dips below 1.5 rho at t = 1, rises again, then closes in.
    pos = np.array([[0.0, 0, 0], [0.0, 0, 600], [500.0, 0, 600], [0.0, 0, 1000], [0.0, 0, 1050]])
    thr = np.array([0, 0, 0, 1, 1], np.uint8)
    np.testing.assert_array_equal(stage_labels(pos, thr), [0, 1, 1, 2, 2])


def test_stage_labels_when_threading_starts_at_once() -> None:
    pos = np.zeros((3, 3))
    np.testing.assert_array_equal(stage_labels(pos, np.ones(3, np.uint8)), [2, 2, 2])


def test_frames_from_switch_counts_from_the_first_threading_frame() -> None:
    # The flag dips later: the first threading frame is t_thr.
    np.testing.assert_array_equal(frames_from_switch(np.array([0, 1, 1, 0])), [-1, 0, 1, 2])
    np.testing.assert_array_equal(frames_from_switch(np.array([0, 0, 1])), [-2, -1, 0])


def test_frames_from_switch_rejects_an_episode_that_never_threads() -> None:
    with pytest.raises(ValueError, match="never reached threading"):
        frames_from_switch(np.array([0, 0]))
    with pytest.raises(ValueError, match="shape"):
        frames_from_switch(np.array([[0, 1], [1, 0]]))
