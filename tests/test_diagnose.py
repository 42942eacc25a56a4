"""``microhook diagnose open-loop``: the switch and response metrics on stand-in policies
that copy, delay, advance or scale the demonstrations' own actions (so that the metric
can fail), the thread-step rule against the scripted expert's step sizes, the model
runner, the run's validation split, and the command on a throwaway run."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from microhook.cli import main
from microhook.data.dataset import DatasetConfig, EpisodeDataset, NormStats
from microhook.data.episode import read_episode
from microhook.data.feature_cache import FeatureCache
from microhook.data.targets import Stage
from microhook.demo.expert import ExpertConfig
from microhook.evaluate.openloop import (
    BackboneFeatures,
    Demonstrations,
    Predictions,
    data_directory,
    predict,
    press_timing,
    screen,
    teacher_forced,
    thread_steps,
)
from microhook.policy.backbones import backbone_for
from microhook.policy.base import ModelOutput, PolicyModel
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.inference import Policy
from microhook.policy.roi import training_cropper
from microhook.policy.untrained import throwaway_run
from microhook.sim.geometry import rotation_camera_from_robot
from microhook.train.trainer import (
    SplitFrames,
    cached_features,
    feature_sources,
    previous_rows,
    training_splits,
)

R_CR = rotation_camera_from_robot(np.deg2rad(30.0))
TINY_RUN = {"dim": 32, "feedforward": 64, "heads": 4, "input_size": 112}
"""The cpu preset's MicroHookACT, narrow, on the ViT at 112 px (8x8 tokens)."""
EXECUTED = 2


@pytest.fixture(scope="module")
def demonstrations(demos):
    """Two validation episodes of the session's three expert takes."""
    return Demonstrations.from_split(EpisodeDataset(demos, "val", DatasetConfig(val_episodes=2)))


def copied(demonstrations, progress=True):
    t = demonstrations.targets
    return Predictions(
        chunks=t["actions"].astype(np.float64).copy(),
        progress=t["progress"].astype(np.float64).copy() if progress else None,
    )


def switch_frames(demonstrations):
    return [int(demonstrations.rows(e)[0]) + s for e, s in enumerate(_t_thr(demonstrations))]


def _t_thr(demonstrations):
    t = demonstrations.targets
    return [int(np.argmax(t["threading"][demonstrations.rows(e)])) for e in range(2)]


def shifted_switch(demonstrations, k):
    """The demonstration's actions and progress with the switch moved k frames later
    (k < 0: earlier): the frames in between repeat the move next to the switch."""
    predictions = copied(demonstrations)
    t = demonstrations.targets
    for switch in switch_frames(demonstrations):
        span = range(switch, switch + k) if k > 0 else range(switch + k, switch)
        source = switch - 1 if k > 0 else switch
        for row in span:
            predictions.chunks[row] = t["actions"][source]
        rows = np.arange(switch - 20, switch + 10)
        predictions.progress[rows] = t["progress"][rows - k]
    return predictions


def test_a_policy_that_copies_the_demonstration_switches_on_time_with_unit_gain(
    demonstrations,
):
    report = screen(demonstrations, copied(demonstrations), EXECUTED)
    assert report["thread_step_um"] == pytest.approx(ExpertConfig().thread_step_um)
    for episode in report["episodes"]:
        assert episode["switch"]["action"]["lag"] == 0
        assert episode["switch"]["progress"]["lag"] == 0
        assert episode["thread_steps_before_switch"] == 0
        assert episode["thread_step_fraction_after_switch"] == 1.0
    for source in ("action", "progress"):
        assert report["summary"]["switch"][source] == {
            "episodes": 2,
            "median_lag": 0.0,
            "early": 0,
            "on_time": 2,
            "late": 0,
            "never": 0,
        }
    response = report["summary"]["response"]
    for axis in ("xy", "z"):
        assert response["fine"][axis]["gain"] == pytest.approx(1.0)
        assert response["fine"][axis]["correlation"] == pytest.approx(1.0)
    for stage in ("fine", "threading"):
        for values in response[stage].values():
            assert values["frames"] > 0
            assert values["rms_um"] == pytest.approx(0.0, abs=1e-9)
            # Threading moves the same every cycle along C-Y and C-Z: no slope to fit.
            assert values["gain"] is None or values["gain"] == pytest.approx(1.0)


@pytest.mark.parametrize(("k", "verdict"), [(1, "on_time"), (2, "on_time"), (3, "late")])
def test_a_delayed_switch_lags_by_the_delay(demonstrations, k, verdict):
    report = screen(demonstrations, shifted_switch(demonstrations, k), EXECUTED)
    for episode in report["episodes"]:
        assert episode["switch"]["action"] == {
            "frame": episode["demonstration_switch"] + k,
            "lag": k,
            "verdict": verdict,
        }
        assert episode["switch"]["progress"]["lag"] == k
    summary = report["summary"]["switch"]["action"]
    assert summary["median_lag"] == k and summary[verdict] == 2


def test_an_early_switch_has_a_negative_lag_and_counts_its_thread_steps(demonstrations):
    report = screen(demonstrations, shifted_switch(demonstrations, -2), EXECUTED)
    for episode in report["episodes"]:
        assert episode["switch"]["action"]["lag"] == -2
        assert episode["switch"]["action"]["verdict"] == "early"
        assert episode["thread_steps_before_switch"] == 2
    assert report["summary"]["switch"]["progress"]["early"] == 2


def test_a_policy_that_never_threads_is_counted_as_never(demonstrations):
    predictions = copied(demonstrations)
    t = demonstrations.targets
    threading = t["stage"] == Stage.THREADING
    predictions.chunks[threading] = t["actions"][np.flatnonzero(~threading)[-1]]
    predictions.progress[:] = -1.0
    report = screen(demonstrations, predictions, EXECUTED)
    for source in ("action", "progress"):
        assert report["summary"]["switch"][source]["never"] == 2
        assert report["summary"]["switch"][source]["median_lag"] is None
    assert all(e["thread_step_fraction_after_switch"] == 0.0 for e in report["episodes"])


def test_a_policy_that_halves_the_in_plane_moves_has_gain_one_half(demonstrations):
    predictions = copied(demonstrations, progress=False)
    predictions.chunks[..., :2] *= 0.5
    report = screen(demonstrations, predictions, EXECUTED)
    assert "progress" not in report["summary"]["switch"]
    fine = report["summary"]["response"]["fine"]
    assert fine["xy"]["gain"] == pytest.approx(0.5)
    assert fine["xy"]["correlation"] == pytest.approx(1.0)
    assert fine["z"]["gain"] == pytest.approx(1.0)
    t = demonstrations.targets
    rows = (t["stage"] == Stage.FINE) & t["action_mask"][:, EXECUTED - 1]
    moves = t["actions"][rows, EXECUTED - 1, :2].astype(np.float64)
    expected = 0.5 * np.sqrt((moves**2).sum(axis=1).mean())
    assert fine["xy"]["rms_um"] == pytest.approx(expected)


def test_a_policy_that_hovers_in_the_coarse_stage_has_mean_ratio_zero(demonstrations):
    """Copying the demonstration moves as far on average (1); holding C's Z still in the
    coarse stage moves none of its descent (0), which a gain about the mean cannot see."""
    copy = screen(demonstrations, copied(demonstrations), EXECUTED)["summary"]["response"]
    assert copy["coarse"]["z"]["frames"] > 0
    for stage in ("coarse", "fine"):
        assert copy[stage]["z"]["mean_ratio"] == pytest.approx(1.0)
    hovering = copied(demonstrations)
    coarse = demonstrations.targets["stage"] == Stage.COARSE
    hovering.chunks[coarse, :, 2] = 0.0
    response = screen(demonstrations, hovering, EXECUTED)["summary"]["response"]
    assert response["coarse"]["z"]["mean_ratio"] == pytest.approx(0.0, abs=1e-12)
    assert response["coarse"]["xy"]["mean_ratio"] == pytest.approx(1.0)
    assert response["coarse"]["z"]["episode_median"]["mean_ratio"] == pytest.approx(0.0)


def test_a_policy_that_ignores_the_image_has_no_gain(demonstrations):
    predictions = copied(demonstrations)
    predictions.chunks[:] = demonstrations.targets["actions"].mean(axis=0)
    fine = screen(demonstrations, predictions, EXECUTED)["summary"]["response"]["fine"]
    assert fine["xy"]["gain"] == pytest.approx(0.0, abs=1e-9)
    assert fine["xy"]["correlation"] is None  # a constant has no correlation
    assert fine["xy"]["rms_um"] > 0.5


def fine_rows(demonstrations):
    """The rows whose whole chunk is fine alignment: the 10th frame on is still in it."""
    t = demonstrations.targets
    rows = np.flatnonzero(t["stage"] == Stage.FINE)
    k = t["actions"].shape[1]
    ahead = np.minimum(rows + k - 1, len(t["frame"]) - 1)
    whole = (t["stage"][ahead] == Stage.FINE) & (t["frame"][ahead] == t["frame"][rows] + k - 1)
    return rows[whole]


def test_the_correction_of_a_copying_policy_is_the_demonstrations(demonstrations):
    correction = screen(demonstrations, copied(demonstrations), EXECUTED)["summary"]["correction"]
    assert correction["frames"] == len(fine_rows(demonstrations)) > 0
    for move in ("executed", "chunk"):
        assert correction[move]["policy"] == pytest.approx(correction[move]["demonstration"])
    # The expert closes its in-plane offset: over a chunk it removes a part of it.
    assert 0.0 < correction["chunk"]["demonstration"] < 1.5


def test_a_policy_that_closes_a_share_of_the_offset_has_that_correction_gain(demonstrations):
    predictions = copied(demonstrations)
    rows = fine_rows(demonstrations)
    offsets = demonstrations.offsets(rows)[:, :2]
    predictions.chunks[rows, EXECUTED - 1, :2] = 0.25 * offsets + 3.0  # a bias is no gain
    predictions.chunks[rows, -1, :2] = 0.8 * offsets
    correction = screen(demonstrations, predictions, EXECUTED)["summary"]["correction"]
    assert correction["executed"]["policy"] == pytest.approx(0.25)
    assert correction["chunk"]["policy"] == pytest.approx(0.8)


def test_a_policy_that_ignores_the_offset_has_no_correction_gain(demonstrations):
    predictions = copied(demonstrations)
    predictions.chunks[:] = demonstrations.targets["actions"].mean(axis=0)
    correction = screen(demonstrations, predictions, EXECUTED)["summary"]["correction"]
    assert correction["executed"]["policy"] == pytest.approx(0.0, abs=1e-9)
    assert correction["chunk"]["policy"] == pytest.approx(0.0, abs=1e-9)


def test_the_offsets_are_the_loop_seen_from_the_tip_in_the_camera_frame(demonstrations, demos):
    t = demonstrations.targets
    row = int(fine_rows(demonstrations)[0])
    path = demos / demonstrations.names[int(t["episode"][row])]
    ep = read_episode(path, images=False)
    frame = int(t["frame"][row])
    expected = ep.R_CR @ (ep.gt.loop_R[frame] - ep.gt.tip_R[frame])
    np.testing.assert_allclose(demonstrations.offsets(np.array([row]))[0], expected)


def test_press_timing_reads_the_move_towards_the_loop(demonstrations):
    rows = fine_rows(demonstrations)
    offsets = demonstrations.offsets(rows)[:, :2]
    targets = dict(demonstrations.targets)
    actions = targets["actions"].copy()
    steps = np.arange(1, actions.shape[1] + 1)
    # Every step closes a tenth of the offset more; nothing moves in C's Z.
    actions[rows, :, :2] = 0.1 * steps[None, :, None] * offsets[:, None, :]
    actions[rows, :, 2] = 0.0
    report = press_timing(replace(demonstrations, targets={**targets, "actions": actions}))
    assert report["frames"] == len(rows)
    size = np.linalg.norm(offsets, axis=1)
    for r in report["table"]:
        low, high = r["offset_um"]
        picked = size[(size >= low) & (size < (high if high is not None else np.inf))]
        assert r["frames"] == len(picked)
        assert r["mean_um"] == pytest.approx(0.1 * r["steps"] * picked.mean())
        assert r["median_um"] == pytest.approx(0.1 * r["steps"] * np.median(picked))
        assert r["moved_share"] == pytest.approx(np.mean(0.1 * r["steps"] * picked > 0.5))
    assert sum(r["frames"] for r in report["table"] if r["steps"] == 1) == len(rows)


def test_the_press_timing_command_prints_and_writes_its_table(demos, tmp_path, capsys):
    out = tmp_path / "timing.json"
    assert (
        main(["diagnose", "press-timing", str(demos), "--val-episodes", "1", "--out", str(out)])
        == 0
    )
    printed = capsys.readouterr().out
    assert "towards the loop, 2 episodes" in printed
    report = json.loads(out.read_text())
    assert report["episodes"] == 2 and report["table"]
    assert {r["steps"] for r in report["table"]} <= {1, 2, 4, 10}


def test_only_the_experts_thread_step_is_a_thread_step():
    expert = ExpertConfig()
    step = expert.thread_step_um
    threading = np.array([[0.0, 0.0, step], [expert.thread_correction_um, 0.0, step]]) @ R_CR.T
    fine, medium = expert.fine_step_um, expert.medium_step_um
    contact = expert.contact_step_um
    not_threading = [
        [fine, 0.0, contact],
        [0.0, -fine, contact],
        [0.0, -2 * fine, contact],  # an overshoot
        [0.0, -4 * fine, contact],  # a slip and an overshoot
        [0.0, fine, 0.0],
        *(
            [0.0, y, z]
            for z in expert.depth_steps_um
            for y in (-2 * expert.coarse_step_um, -2 * medium, -medium, 0, medium)
        ),
    ]
    # Stage moves are whole um in {R}: fine moves as the stage makes them (an overshoot
    # among them) and an approach step seen in a demonstration; then the approach's
    # smallest C-Z step with the C-Y move that cancels its R-Y component.
    for move_R in ([0, -2, 4], [0, -3, 4], [0, -1, 3], [0, 1, 2], [0, -1, 18]):
        not_threading.append(R_CR @ np.array(move_R, dtype=float))
    z = expert.depth_steps_um[-1]
    not_threading.append([0.0, -z * np.tan(np.deg2rad(30.0)), z])
    assert thread_steps(threading, R_CR, step).all()
    assert not thread_steps(np.array(not_threading), R_CR, step).any()


class StandIn(PolicyModel):
    """Reads the row from the feature map and returns that row's normalised chunk, and
    a stage chosen per row (HLF-like when ``stages`` is given)."""

    def __init__(self, chunks, stages=None):
        super().__init__()
        self.chunks = torch.as_tensor(chunks, dtype=torch.float32)
        self.stages = None if stages is None else torch.as_tensor(stages)
        self.given = []
        self.local_rows = []
        self.previous_rows = []

    def forward(self, batch):
        raise NotImplementedError

    def predict_action_chunk(self, features, stage=None, *, previous=None, local_features=None):
        rows = features[:, 0, 0, 0].long()
        if local_features is not None:
            self.local_rows.append(local_features[:, 0, 0, 0].long() - 100)
        if previous is not None:
            self.previous_rows.append(previous[:, 0, 0, 0].long())
        if self.stages is None:
            return ModelOutput(self.chunks[rows], progress=rows.float())
        self.given.append(None if stage is None else stage.clone())
        chosen = self.stages[rows]
        return ModelOutput(self.chunks[rows], stage=chosen if stage is None else stage)


def test_predict_denormalises_every_row_and_carries_hlfs_stage_along_each_episode():
    stats = NormStats((1.0, -2.0, 10.0), (2.0, 3.0, 4.0), 0.0, 1.0, 3, 300.0, (), 5.0)
    moves = np.random.default_rng(0).normal(0, 20, (7, 3, 3))
    features = np.zeros((7, 2, 1, 1), dtype=np.float16)
    features[:, 0, 0, 0] = np.arange(7)
    episode = np.array([0, 0, 0, 0, 1, 1, 1])
    model = StandIn(stats.normalize_actions(moves))
    out = predict(model, stats, features, episode, torch.device("cpu"), batch_size=3)
    np.testing.assert_allclose(out.chunks, moves, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(out.progress, np.arange(7))
    assert out.stage is None
    # A ROI run's crop maps reach the model row by row with the frames' own.
    cpu = torch.device("cpu")
    predict(model, stats, features, episode, cpu, batch_size=3, local_features=features + 100)
    np.testing.assert_array_equal(torch.cat(model.local_rows).numpy(), np.arange(7))
    # A run with a previous_frame_gap reads each row's previous frame, as training pairs
    # them: frame t - 2 of the same episode, clamped to its first frame.
    earlier = previous_rows({"episode": episode, "frame": np.array([0, 1, 2, 3, 0, 1, 2])}, 2)
    predict(model, stats, features, episode, cpu, batch_size=3, previous=earlier)
    np.testing.assert_array_equal(torch.cat(model.previous_rows).numpy(), [0, 0, 0, 1, 4, 4, 4])
    hlf = StandIn(stats.normalize_actions(moves), stages=[0, 2, 1, 0, 1, 0, 2])
    out = predict(hlf, stats, features, episode, torch.device("cpu"), batch_size=3)
    np.testing.assert_array_equal(out.stage, [0, 2, 2, 2, 1, 1, 2])
    assert hlf.given[0] is None and hlf.given[-1] is not None


@pytest.fixture(scope="module")
def tiny_run(demos, tmp_path_factory):
    """An untrained MicroHookACT at 112 px as if trained on the first two takes."""
    run = throwaway_run(tmp_path_factory.mktemp("diagnose") / "run", **TINY_RUN)
    set_trained(run, ("episode_0000.h5", "episode_0001.h5"))
    return run


def set_trained(run, episodes):
    stats = NormStats.load(run / "norm_stats.json")
    replace(stats, episodes=tuple(episodes)).save(run / "norm_stats.json")


def test_the_command_screens_the_runs_validation_episode(tiny_run, demos, tmp_path, capsys):
    out = tmp_path / "screen.json"
    assert (
        main(["diagnose", "open-loop", str(tiny_run), "--data", str(demos), "--out", str(out)]) == 0
    )
    table = capsys.readouterr().out
    assert "switch to threading" in table and "episode_0002.h5" in table
    report = json.loads(out.read_text())
    assert report["val_episodes"] == 1
    assert [e["episode"] for e in report["episodes"]] == ["episode_0002.h5"]
    assert set(report["summary"]["switch"]) == {"action", "progress"}
    frames = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1)).targets()["frame"]
    assert report["episodes"][0]["frames"] == len(frames)
    assert main(["diagnose", "open-loop", str(tiny_run), "--data", str(demos), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["features"] == {"from": "feature cache", "episodes_cached": 1}
    assert printed["summary"] == report["summary"]
    assert json.loads((tiny_run / "open_loop_best.json").read_text()) == printed


def test_held_out_episodes_are_screened_all(tiny_run, demos, tmp_path, capsys):
    """--held-out screens every usable episode of a directory the run never trained on,
    and takes neither --data nor --val-episodes."""
    out = tmp_path / "held_out.json"
    command = ["diagnose", "open-loop", str(tiny_run), "--held-out", str(demos), "--out", str(out)]
    assert main(command) == 0
    assert "on 3 held-out episodes of" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["held_out"] is True and report["val_episodes"] == 3
    names = [e["episode"] for e in report["episodes"]]
    assert names == [p.name for p in sorted(demos.glob("episode_*.h5"))]
    assert set(report["summary"]["response"]) == {"coarse", "fine", "threading"}
    assert "without --data and --val-episodes" in refused(
        capsys, tiny_run, "--held-out", demos, "--data", demos
    )
    assert "no such directory of episodes (--held-out)" in refused(
        capsys, tiny_run, "--held-out", tmp_path / "none"
    )


def test_a_trained_backbone_computes_the_features_the_cache_holds(tiny_run, demos):
    policy = Policy.load(tiny_run)
    _, val_set = training_splits(policy.config, demos, 1)
    sources = feature_sources(val_set, val_set, 0, policy.config.seed)[-1]
    cached = cached_features(policy.config, policy.backbone, [sources], FeatureCache(), False)
    computed = BackboneFeatures(SplitFrames([f for f, _ in sources]), policy)
    rows = np.array([0, 5, len(computed) - 1])
    np.testing.assert_allclose(
        computed[rows].numpy(), cached[0][rows].astype(np.float32), atol=2e-2, rtol=2e-3
    )


def policy_on_frames(run, demos, rows):
    """The run's Policy on the validation frames ``rows``, one call each (closed-loop's
    path: the backbone, and a ROI run's crop pass, on the frame itself)."""
    policy = Policy.load(run)
    val_set = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1))
    return [policy.predict_action_chunk({"image": val_set.frame(int(r))}) for r in rows]


def test_the_screen_runs_the_policy_on_the_frames_it_names(tiny_run, demos):
    _, predictions, record = teacher_forced(tiny_run, demos)
    assert record["features"]["from"] == "feature cache"
    rows = np.array([0, 40, len(predictions.chunks) - 1])
    for row, out in zip(rows, policy_on_frames(tiny_run, demos, rows), strict=True):
        # The cache holds float16 features.
        np.testing.assert_allclose(predictions.chunks[row], out.chunk, atol=0.05, rtol=0.02)
        assert predictions.progress[row] == pytest.approx(out.progress, abs=0.02)


def test_a_previous_frame_run_is_screened_on_the_frame_pairs_a_rollout_reads(demos, tmp_path):
    run = throwaway_run(tmp_path / "temporal", **TINY_RUN, previous_frame_gap=EXECUTED)
    set_trained(run, ("episode_0000.h5", "episode_0001.h5"))
    _, predictions, record = teacher_forced(run, demos)
    assert record["features"]["previous_frame"].startswith(f"frame t - {EXECUTED} ")
    # A rollout calls the policy every executed_steps (= gap) cycles, from its first
    # frame on, and each call reads the previous call's frame: the screen's rows 0, 2, 4.
    rows = np.arange(0, 3 * EXECUTED, EXECUTED)
    policy = Policy.load(run)
    val_set = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1))
    for row in rows:
        out = policy.predict_action_chunk({"image": val_set.frame(int(row))})
        np.testing.assert_allclose(predictions.chunks[row], out.chunk, atol=0.05, rtol=0.02)
    # The same frames read as a still scene give other chunks: the pairing matters.
    still = Policy.load(run).predict_action_chunk({"image": val_set.frame(int(rows[-1]))})
    assert np.abs(still.chunk - predictions.chunks[rows[-1]]).max() > 0.05


@pytest.mark.slow
def test_a_roi_run_is_screened_on_the_crops_it_trained_on(tiny_run, demos, tmp_path):
    locator = shutil.copytree(tiny_run, tmp_path / "locator")
    config = PolicyConfig.load(locator / "config.json")
    (locator / "backbone.json").write_text(json.dumps(backbone_for(config).describe()))
    roi = {"local_source": "roi", "roi_locator": str(locator), "roi_crop_px": 56}
    run = throwaway_run(tmp_path / "roi", **TINY_RUN, **roi)
    training_cropper(PolicyConfig.load(run / "config.json"), backbone_for(config), run)
    set_trained(run, ("episode_0000.h5", "episode_0001.h5"))
    _, predictions, record = teacher_forced(run, demos)
    assert record["features"]["local_features"] == "ROI crops, feature cache"
    rows = np.array([10, len(predictions.chunks) - 10])
    for row, out in zip(rows, policy_on_frames(run, demos, rows), strict=True):
        np.testing.assert_allclose(predictions.chunks[row], out.chunk, atol=0.05, rtol=0.02)


def refused(capsys, *argv):
    assert main(["diagnose", "open-loop", *map(str, argv)]) == 2
    return capsys.readouterr().err


def test_an_unknown_run_is_refused_naming_it(tmp_path, demos, capsys):
    err = refused(capsys, tmp_path / "nothing", "--data", demos)
    assert str(tmp_path / "nothing" / "config.json") in err


def test_a_run_without_validation_episodes_is_refused(tiny_run, demos, tmp_path, capsys):
    run = shutil.copytree(tiny_run, tmp_path / "run")
    set_trained(run, [p.name for p in sorted(demos.glob("episode_*.h5"))])
    err = refused(capsys, run, "--data", demos)
    assert f"{run / 'norm_stats.json'}: field 'episodes'" in err
    assert "no validation episode" in err
    assert "--val-episodes: expected at least 1" in refused(
        capsys, tiny_run, "--data", demos, "--val-episodes", 0
    )


def test_episodes_the_run_did_not_train_on_are_refused(tiny_run, demos, tmp_path, capsys):
    run = shutil.copytree(tiny_run, tmp_path / "run")
    set_trained(run, ("episode_0000.h5", "episode_0002.h5"))
    err = refused(capsys, run, "--data", demos)
    assert "field 'episodes'" in err and "'episode_0002.h5' there and 'episode_0001.h5' here" in err
    # A validation split of another size is not the run's either.
    err = refused(capsys, tiny_run, "--data", demos, "--val-episodes", 2)
    assert "field 'episodes'" in err


def test_the_data_directory_is_given_or_reproduces(tmp_path):
    out = tmp_path / "out"
    for folder in (
        "runs/microhookact",
        "runs/microhookact_round1",
        "demos",
        "data/microhookact_round1",
    ):
        (out / folder).mkdir(parents=True)
    assert data_directory(out / "runs" / "microhookact", None) == out / "demos"
    round_run = out / "runs" / "microhookact_round1"
    assert data_directory(round_run, None) == out / "data" / "microhookact_round1"
    assert data_directory(round_run, out / "demos") == out / "demos"
    with pytest.raises(ValueError, match="pass --data"):
        data_directory(tmp_path / "elsewhere", None)
    with pytest.raises(FileNotFoundError, match="missing"):
        data_directory(round_run, tmp_path / "missing")


def test_a_fine_tuned_run_needs_its_validation_size(tiny_run, demos, tmp_path, capsys):
    run = shutil.copytree(tiny_run, tmp_path / "run")
    (run / "init_from.json").write_text("{}")
    assert "pass --val-episodes" in refused(capsys, run, "--data", demos)
