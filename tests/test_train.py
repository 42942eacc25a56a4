"""Trainer: parallel cached features, exact resume, checkpoints that load and refuse
configs that do not match."""

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from microhook.data.dataset import DatasetConfig, EpisodeDataset, NormStats
from microhook.data.feature_cache import FeatureCache
from microhook.policy.backbones import backbone_for
from microhook.policy.configuration_microhook import PolicyConfig, preset
from microhook.policy.inference import Policy
from microhook.train.trainer import (
    cached_features,
    epoch_order,
    evaluate_loss,
    feature_sources,
    train,
    weight_average,
)

# The preset's ViT at 112 px (8x8 tokens, a quarter of its cost): these tests are about
# the trainer, not the backbone.
TINY = preset("cpu").replace(
    dim=32, feedforward=64, heads=4, epochs=2, batch_size=16, input_size=112
)


@pytest.fixture(scope="module")
def cache():
    """The session's cache (conftest): the pipeline tests' features of the same demos at
    the same backbone size are hits here."""
    return FeatureCache()


def _splits(demos):
    config = DatasetConfig(val_episodes=1)
    return EpisodeDataset(demos, "train", config), EpisodeDataset(demos, "val", config)


# The cache stores float16 (steps of up to 2^-10 of the value): a feature near 65 computed
# in another batch rounded 0.026 away from the float32 one, over the absolute tolerance.
FP16 = 2e-3
# The tests of computing features into an empty cache run the ViT at 56 px (4x4 tokens):
# they are about which features are computed where, not about their size.
FEATURES_ONLY = TINY.replace(input_size=56)


@pytest.mark.slow
def test_parallel_feature_workers_match_one_process(demos, tmp_path):
    data = tmp_path / "data"  # one training and one validation episode: three sources
    data.mkdir()
    for name in ("episode_0000.h5", "episode_0002.h5"):
        shutil.copy(demos / name, data / name)
    backbone = backbone_for(FEATURES_ONLY)
    train_set, val_set = _splits(data)
    arrays = feature_sources(train_set, val_set, 1, seed=0)
    parallel = cached_features(
        FEATURES_ONLY, backbone, arrays, FeatureCache(tmp_path / "parallel"), progress=False
    )
    assert [len(f) for f in parallel] == [len(train_set), len(train_set), len(val_set)]
    serial_cache = FeatureCache(tmp_path / "serial")
    for sources, features in zip(arrays, parallel, strict=True):
        serial = np.concatenate(
            [serial_cache.get_or_compute(backbone, f, e, progress=False) for f, e in sources]
        )
        np.testing.assert_allclose(
            serial.astype(np.float32), np.asarray(features, np.float32), atol=2e-2, rtol=FP16
        )
    # The augmented copy really differs from the clean frames.
    assert not np.allclose(np.asarray(parallel[0]), np.asarray(parallel[1]))
    # Row i of the clean array is the feature of the dataset's sample i.
    last = len(train_set) - 1
    with torch.inference_mode():
        image = torch.from_numpy(train_set.frame(last)).permute(2, 0, 1)[None]
        direct = backbone(image).numpy()[0]
    np.testing.assert_allclose(parallel[0][last].astype(np.float32), direct, atol=2e-2, rtol=FP16)


@pytest.mark.slow
def test_added_episodes_compute_only_their_own_features(demos, tmp_path):
    episodes = sorted(demos.glob("episode_*.h5"))
    data = tmp_path / "data"
    data.mkdir()
    for path in (episodes[0], episodes[-1]):  # the last one is the validation episode
        shutil.copy(path, data / path.name)
    cache = FeatureCache(tmp_path / "cache")
    backbone = backbone_for(FEATURES_ONLY)
    sources = feature_sources(*_splits(data), 1, 0)
    before = cached_features(FEATURES_ONLY, backbone, sources, cache, False)
    entries = set(cache.root.iterdir())
    assert len(entries) == 3  # clean and augmented training episode, validation episode
    shutil.copy(episodes[1], data / episodes[1].name)
    sources = feature_sources(*_splits(data), 1, 0)
    after = cached_features(FEATURES_ONLY, backbone, sources, cache, False)
    assert len(set(cache.root.iterdir()) - entries) == 2  # only the new episode's two
    first = len(before[0])
    np.testing.assert_array_equal(after[0][np.arange(first)], before[0][np.arange(first)])
    np.testing.assert_array_equal(np.asarray(after[-1]), np.asarray(before[-1]))


@pytest.mark.parametrize("ema_decay", [0.0, 0.9])
def test_resume_continues_the_run_exactly(demos, cache, tmp_path, ema_decay):
    config = TINY.replace(ema_decay=ema_decay)
    straight = train(config, demos, tmp_path / "a", cache=cache, progress=False, val_episodes=1)
    train(config, demos, tmp_path / "b", cache=cache, progress=False, max_epochs=1, val_episodes=1)
    resumed = train(
        config, demos, tmp_path / "b", cache=cache, progress=False, resume=True, val_episodes=1
    )
    assert len(resumed.history) == 2
    for key in ("train_loss", "val_loss", "val_switch_loss"):
        assert resumed.history[1][key] == pytest.approx(straight.history[1][key], rel=1e-6)
    a = load_file(tmp_path / "a" / "last" / "model.safetensors")
    b = load_file(tmp_path / "b" / "last" / "model.safetensors")
    for name, tensor in a.items():
        torch.testing.assert_close(b[name], tensor, rtol=1e-5, atol=1e-6)


def test_the_weight_average_warms_up_then_decays():
    model = torch.nn.Linear(1, 1, bias=False)
    average = weight_average(model, decay=0.5)
    values = [2.0, 4.0, 8.0]
    for value in values:
        model.weight.data.fill_(value)
        average.update_parameters(model)
    # first update copies; then n=1: min(0.5, 2/11) keeps 2/11; n=2: min(0.5, 3/12) keeps 1/4
    expected = 2.0
    expected = 2 / 11 * expected + 9 / 11 * 4.0
    expected = 1 / 4 * expected + 3 / 4 * 8.0
    assert average.module.weight.item() == pytest.approx(expected)


def _val_split(demos, cache, run):
    """The validation features, targets and normalisation a run was validated on."""
    _, val_set = _splits(demos)
    sources = feature_sources(val_set, val_set, 0, 0)[-1:]
    [features] = cached_features(TINY, backbone_for(TINY), sources, cache, progress=False)
    return features, val_set.targets(), NormStats.load(run / "norm_stats.json")


def test_the_weight_average_is_validated_and_checkpointed(demos, cache, tmp_path):
    run = tmp_path / "ema"
    config = TINY.replace(ema_decay=0.9)
    history = train(config, demos, run, cache=cache, progress=False, val_episodes=1).history
    state = torch.load(run / "last" / "state.pt", weights_only=False)
    saved = load_file(run / "last" / "model.safetensors")
    for name, tensor in saved.items():
        torch.testing.assert_close(tensor, state["average"][f"module.{name}"])
    assert any(not torch.equal(saved[n], t) for n, t in state["training_weights"].items())
    # Evaluation loads the average, and the logged validation loss is the average's.
    policy = Policy.load(run, checkpoint="last")
    for name, tensor in policy.model.state_dict().items():
        torch.testing.assert_close(tensor, saved[name])
    features, targets, stats = _val_split(demos, cache, run)
    loss = evaluate_loss(policy.model, features, targets, stats, TINY.batch_size)["loss"]
    assert history[-1]["val_loss"] == pytest.approx(loss, rel=1e-5)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="ema_decay"):
            train(TINY.replace(ema_decay=bad), demos, tmp_path / "bad", cache=cache)
        assert not (tmp_path / "bad").exists()


def test_training_without_a_validation_split_is_refused(demos, cache, tmp_path):
    # The best checkpoint is picked on the validation loss: none would be an unclear failure.
    with pytest.raises(ValueError, match=r"val_episodes.*at least 1, got 0"):
        train(TINY, demos, tmp_path / "run", cache=cache, progress=False, val_episodes=0)
    assert not (tmp_path / "run").exists()


def test_the_switch_loss_covers_the_frames_near_the_switch_only(demos, cache, tmp_path):
    run = tmp_path / "run"
    history = train(
        TINY, demos, run, cache=cache, progress=False, max_epochs=1, val_episodes=1
    ).history
    model = Policy.load(run, checkpoint="last").model
    features, targets, stats = _val_split(demos, cache, run)
    near = np.flatnonzero(np.abs(targets["from_switch"]) <= TINY.switch_window)
    assert 0 < near.size < len(features)
    loss = evaluate_loss(model, features, targets, stats, TINY.batch_size, near)["loss"]
    assert history[0]["val_switch_loss"] == pytest.approx(loss, rel=1e-5)
    assert history[0]["val_switch_loss"] != pytest.approx(history[0]["val_loss"], rel=1e-3)
    assert evaluate_loss(model, features, targets, stats, TINY.batch_size, near[:0]) == {}


def _resume(config, demos, cache, run):
    return train(config, demos, run, cache=cache, progress=False, resume=True, val_episodes=1)


def test_resume_with_more_epochs_extends_the_run(demos, cache, tmp_path):
    train(TINY, demos, tmp_path / "r", cache=cache, progress=False, val_episodes=1)
    longer = _resume(TINY.replace(epochs=3), demos, cache, tmp_path / "r")
    assert [record["epoch"] for record in longer.history] == [1, 2, 3]
    assert PolicyConfig.load(tmp_path / "r" / "config.json").epochs == 3
    with pytest.raises(ValueError, match="field 'epochs': expected at least 3"):
        _resume(TINY, demos, cache, tmp_path / "r")


def test_resume_with_another_config_is_refused(demos, cache, tmp_path):
    train(TINY, demos, tmp_path / "r", cache=cache, progress=False, max_epochs=1, val_episodes=1)
    with pytest.raises(ValueError, match="another config: field 'lr'"):
        _resume(TINY.replace(lr=1e-3), demos, cache, tmp_path / "r")


def test_a_loaded_policy_acts_like_the_trained_model(demos, cache, tmp_path):
    run = tmp_path / "run"
    train(TINY, demos, run, cache=cache, progress=False, max_epochs=1, val_episodes=1)
    first, second = Policy.load(run), Policy.load(run)
    image = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1)).frame(5)
    out_a, out_b = (
        first.predict_action_chunk({"image": image}),
        second.predict_action_chunk({"image": image}),
    )
    assert out_a.chunk.shape == (TINY.chunk, 3)
    np.testing.assert_array_equal(out_a.chunk, out_b.chunk)
    # select_action executes the chunk's first executed_steps steps, then calls again.
    first.reset()
    steps = [first.select_action({"image": image}) for _ in range(TINY.executed_steps)]
    np.testing.assert_allclose(np.cumsum(steps, axis=0), out_a.chunk[: TINY.executed_steps])
    assert out_a.attention.shape == first.model.visual.grid
    assert 0.0 <= out_a.w_local <= 1.0


def test_a_checkpoint_whose_config_does_not_match_is_refused(demos, cache, tmp_path):
    run = tmp_path / "run"
    train(TINY, demos, run, cache=cache, progress=False, max_epochs=1, val_episodes=1)
    config = json.loads((run / "config.json").read_text())
    config["dim"] = 48  # the weights were trained with dim 32
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"model\.safetensors"):
        Policy.load(run)
    config["dim"] = 32
    config["slot_count"] = 2  # a field this version does not know
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="'slot_count'"):
        Policy.load(run)


def test_companded_actions_train_save_and_act_in_um(demos, cache, tmp_path):
    run = tmp_path / "run"
    train(
        TINY.replace(action_compand_um=5.0),
        demos,
        run,
        cache=cache,
        progress=False,
        max_epochs=1,
        val_episodes=1,
    )
    policy = Policy.load(run)
    assert policy.stats.action_compand_um == 5.0
    image = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1)).frame(5)
    chunk = policy.predict_action_chunk({"image": image}).chunk
    assert chunk.shape == (TINY.chunk, 3) and np.isfinite(chunk).all()
    # A config saved before the field existed loads as the linear normalisation.
    config = json.loads((run / "config.json").read_text())
    del config["action_compand_um"]
    (run / "config.json").write_text(json.dumps(config))
    assert PolicyConfig.load(run / "config.json").action_compand_um == 0.0


def test_epoch_order_without_emphasis_is_the_plain_shuffle():
    plain = np.random.default_rng(3).permutation(50)
    emphasised = np.array([1, 2, 3])
    np.testing.assert_array_equal(epoch_order(50, emphasised, 0, np.random.default_rng(3)), plain)


def test_epoch_order_weighs_the_emphasised_rows_at_the_same_length():
    emphasised = np.arange(10)
    counts = np.zeros(100)
    for seed in range(200):
        order = epoch_order(100, emphasised, 4, np.random.default_rng(seed))
        assert order.shape == (100,) and order.min() >= 0 and order.max() < 100
        counts += np.bincount(order, minlength=100)
    # Pool of 100 + 40 rows cut to 100: an emphasised row 5/1.4, any other 1/1.4 per epoch.
    assert counts[:10].mean() / 200 == pytest.approx(5 / 1.4, rel=0.05)
    assert counts[10:].mean() / 200 == pytest.approx(1 / 1.4, rel=0.05)
    with pytest.raises(ValueError, match="switch_repeats"):
        epoch_order(100, emphasised, -1, np.random.default_rng(0))


def test_switch_repeats_changes_what_an_epoch_trains_on(demos, cache, tmp_path):
    losses = {}
    for repeats in (0, 4):
        run = tmp_path / f"repeats{repeats}"
        config = TINY.replace(switch_repeats=repeats, switch_window=2)
        train(config, demos, run, cache=cache, progress=False, max_epochs=1, val_episodes=1)
        assert PolicyConfig.load(run / "config.json").switch_repeats == repeats
        losses[repeats] = json.loads((run / "history.json").read_text())[0]["train_loss"]
    assert losses[0] != losses[4]
    for field in ("switch_repeats", "switch_window"):
        with pytest.raises(ValueError, match=field):
            train(TINY.replace(**{field: -1}), demos, tmp_path / "bad", cache=cache)
        assert not (tmp_path / "bad").exists()  # refused before anything is written


def test_fine_tuning_starts_from_the_runs_weights_and_normalisation(demos, cache, tmp_path):
    base = tmp_path / "base"
    train(TINY, demos, base, cache=cache, progress=False, max_epochs=1, val_episodes=1)
    tuned = tmp_path / "tuned"
    config = TINY.replace(epochs=1, lr=1e-30)  # a step too small to move the weights
    train(config, demos, tuned, cache=cache, progress=False, val_episodes=1, init_from=base)
    a = load_file(base / "best" / "model.safetensors")
    b = load_file(tuned / "last" / "model.safetensors")
    for name, tensor in a.items():
        torch.testing.assert_close(b[name], tensor)
    assert (tuned / "norm_stats.json").read_text() == (base / "norm_stats.json").read_text()
    record = json.loads((tuned / "init_from.json").read_text())
    assert record["run"] == str(base) and record["weights"].startswith("sha256:")
    # Another model cannot start from these weights.
    with pytest.raises(ValueError, match="field 'dim'"):
        train(
            TINY.replace(dim=48),
            demos,
            tmp_path / "x",
            cache=cache,
            progress=False,
            val_episodes=1,
            init_from=base,
        )


def test_the_cli_resumes_a_run_with_its_own_config(demos, tmp_path, capsys):
    from microhook.cli import main

    run = tmp_path / "run"
    tiny = ["dim=32", "feedforward=64", "epochs=1", "batch_size=16", "crop_centre=peak"]
    tiny += ["input_size=112"]  # the ViT at a quarter of its cost, as TINY
    common = ["train", "--data", str(demos), "--out", str(run), "--val-episodes", "1"]
    assert main([*common, *[a for pair in tiny for a in ("--set", pair)]]) == 0
    # Only the change is given: the run's crop centre and sizes come from its config.json.
    assert main([*common, "--resume", "--set", "epochs=2"]) == 0
    saved = PolicyConfig.load(run / "config.json")
    assert (saved.epochs, saved.crop_centre, saved.dim) == (2, "peak", 32)
    assert len(json.loads((run / "history.json").read_text())) == 2
    assert main([*common, "--resume", "--method", "hlf", "--set", "epochs=3"]) == 2
    assert "--preset and --method do not apply" in capsys.readouterr().err
    assert len(json.loads((run / "history.json").read_text())) == 2


def test_the_colour_filter_reaches_the_augmented_copies_only(demos):
    train_set, val_set = _splits(demos)
    plain = feature_sources(train_set, val_set, 1, 0)
    tinted = feature_sources(train_set, val_set, 1, 0, colour_filter=0.8)
    assert [e for _, e in tinted[0]] == [e for _, e in plain[0]]  # clean frames as they were
    assert {e["augment"]["colour_filter"] for _, e in tinted[1]} == {0.8}
    assert all("colour_filter" not in e["augment"] for _, e in plain[1])
