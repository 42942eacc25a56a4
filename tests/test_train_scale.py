"""Training at scale: the same loss curve as the trainer before its speed-up, devices and
bf16, a learnable backbone without the feature cache, and DDP under torchrun."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from microhook.data.dataset import DatasetConfig, EpisodeDataset
from microhook.data.feature_cache import FeatureCache
from microhook.devices import autocast, resolve_device, resolve_precision
from microhook.policy.configuration_microhook import preset
from microhook.policy.inference import Policy
from microhook.train.trainer import backbone_for, train

FIXTURE = Path(__file__).parent / "fixtures" / "train_tiny_losses.json"
RECORDED = json.loads(FIXTURE.read_text())
TINY = preset("cpu").replace(**RECORDED["config"])
# A ResNet-18 trained with the policy, at 64 px (a 2x2 layer4 map): the paper's learnable
# rows of Table II at a size a test affords.
LEARNABLE = TINY.replace(
    method="microact3d",
    backbone="resnet18",
    random_backbone=True,
    learnable_backbone=True,
    input_size=64,
    backbone_block=None,
    backbone_stride=None,
    augment_copies=1,
)


@pytest.fixture(scope="module")
def cache():
    """The session's feature cache (conftest): the features of the session's demos (what
    ``collect(out, 3)`` makes, as recorded) are computed once for the whole suite."""
    return FeatureCache()


def test_auto_resolves_to_a_device_this_machine_has():
    device = resolve_device("auto")
    assert device.type in ("cpu", "cuda", "mps")
    assert resolve_device("cpu") == torch.device("cpu")
    if device.type == "cpu":
        assert resolve_precision("auto", device) == "fp32"  # bf16 is emulated on CPUs
    assert resolve_precision("bf16", torch.device("cpu")) == "bf16"


def test_bad_device_and_precision_are_refused_by_name():
    with pytest.raises(ValueError, match="device: expected one of"):
        resolve_device("tpu")
    with pytest.raises(ValueError, match="precision: expected one of"):
        resolve_precision("fp16", torch.device("cpu"))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU"):
            resolve_device("cuda")


def test_bf16_autocast_runs_matrix_products_in_bf16():
    layer = torch.nn.Linear(4, 4)
    with autocast(torch.device("cpu"), "bf16"):
        assert layer(torch.ones(2, 4)).dtype == torch.bfloat16
    with autocast(torch.device("cpu"), "fp32"):
        assert layer(torch.ones(2, 4)).dtype == torch.float32


@pytest.mark.slow
def test_a_fixed_seed_training_gives_the_recorded_loss_curve(demos, cache, tmp_path):
    """The step losses of the trainer before its speed-up (tests/fixtures, recorded from
    that code on this dataset and config) within float noise: the same batches, copies,
    dropout and noise, only faster."""
    result = train(TINY, demos, tmp_path / "run", cache=cache, progress=False, val_episodes=1)
    np.testing.assert_allclose(result.step_losses, RECORDED["step_losses"], rtol=2e-3)
    for new, old in zip(result.history, RECORDED["history"], strict=True):
        assert new["val_loss"] == pytest.approx(old["val_loss"], rel=2e-3)


def test_bf16_training_follows_the_fp32_curve(demos, cache, tmp_path):
    result = train(
        TINY,
        demos,
        tmp_path / "run",
        cache=cache,
        progress=False,
        val_episodes=1,
        max_epochs=1,
        device="cpu",
        precision="bf16",
    )
    recorded = RECORDED["step_losses"][: len(result.step_losses)]
    # bf16 keeps 8 bits of mantissa: the same curve to a few percent, not to float noise.
    np.testing.assert_allclose(result.step_losses, recorded, rtol=0.1)
    assert not np.allclose(result.step_losses, recorded, rtol=1e-5)


def test_without_the_cache_the_frozen_backbone_gives_the_cached_curve(demos, cache, tmp_path):
    """Frames through the backbone at every step (each augmented copy augmented as read)
    train like their cached features, up to the cache's float16 rounding."""
    run = tmp_path / "run"
    result = train(
        TINY,
        demos,
        run,
        cache=cache,
        progress=False,
        val_episodes=1,
        max_epochs=1,
        use_feature_cache=False,
    )
    recorded = RECORDED["step_losses"][: len(result.step_losses)]
    np.testing.assert_allclose(result.step_losses, recorded, rtol=2e-2)
    assert not (run / "last" / "backbone.safetensors").exists()  # frozen: nothing to save


@pytest.mark.slow
def test_a_learnable_backbone_trains_without_the_cache_and_is_saved(demos, tmp_path):
    empty = FeatureCache(tmp_path / "unused_cache")
    run = tmp_path / "run"
    result = train(LEARNABLE, demos, run, cache=empty, progress=False, val_episodes=1, max_epochs=1)
    assert not empty.root.exists()  # nothing was cached
    assert np.isfinite(result.step_losses).all()
    saved = load_file(run / "last" / "backbone.safetensors")
    policy = Policy.load(run, checkpoint="last")
    initial = backbone_for(LEARNABLE).state_dict()
    # The backbone's weights moved with the policy's, and the checkpoint holds them.
    trained = policy.backbone.state_dict()
    assert any(not torch.equal(t, initial[n]) for n, t in trained.items() if t.is_floating_point())
    for name, tensor in trained.items():
        torch.testing.assert_close(tensor, saved[name])
    image = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1)).frame(3)
    assert policy.predict_action_chunk({"image": image}).chunk.shape == (LEARNABLE.chunk, 3)
    (run / "last" / "backbone.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"backbone\.safetensors"):
        Policy.load(run, checkpoint="last")


def test_a_policy_runs_in_bf16(demos, cache, tmp_path):
    run = tmp_path / "run"
    train(TINY, demos, run, cache=cache, progress=False, val_episodes=1, max_epochs=1)
    image = EpisodeDataset(demos, "val", DatasetConfig(val_episodes=1)).frame(3)
    fp32 = Policy.load(run, device="cpu").predict_action_chunk({"image": image})
    bf16 = Policy.load(run, device="cpu", precision="bf16").predict_action_chunk({"image": image})
    assert bf16.chunk.dtype == np.float64 and bf16.attention.dtype == np.float32
    scale = np.abs(fp32.chunk).max()
    np.testing.assert_allclose(bf16.chunk, fp32.chunk, atol=0.1 * scale)


DDP_CONFIG = TINY.replace(epochs=1)


@pytest.mark.slow
def test_two_ranks_under_torchrun_train_like_one_process_with_two_micro_batches(
    demos, cache, tmp_path
):
    """gloo on the CPU: every rank shards each step's batch, DDP averages the gradients;
    one process averaging the same two shards (--micro-batches 2) makes the same
    updates, and only rank 0 writes the run."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each rank has: another thread count sums in another order
    try:
        single = train(
            DDP_CONFIG,
            demos,
            tmp_path / "one",
            cache=cache,
            progress=False,
            val_episodes=1,
            micro_batches=2,
        )
    finally:
        torch.set_num_threads(threads)
    sets = [f"{f}={getattr(DDP_CONFIG, f)}" for f in sorted({*RECORDED["config"], "epochs"})]
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "microhook.cli", "train", "--data", str(demos), "--out", str(tmp_path / "ddp"),
        "--val-episodes", "1", "--device", "cpu", "--precision", "fp32",
        *[arg for s in sets for arg in ("--set", s)],
    ]  # fmt: skip
    # $MICROHOOK_CACHE is the session's: the ranks read the features cached above.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parents[1] / "src"), *sys.path])
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("trained ") == 1  # rank 0 reports, rank 1 stays quiet
    one = load_file(tmp_path / "one" / "last" / "model.safetensors")
    ddp = load_file(tmp_path / "ddp" / "last" / "model.safetensors")
    for name, tensor in one.items():
        torch.testing.assert_close(ddp[name], tensor, rtol=1e-4, atol=1e-5)
    history = json.loads((tmp_path / "ddp" / "history.json").read_text())
    assert history[0]["train_loss"] == pytest.approx(single.history[0]["train_loss"], rel=1e-4)
    assert history[0]["val_loss"] == pytest.approx(single.history[0]["val_loss"], rel=1e-4)
    # ... and not the one-shard run's (the recorded one): the shards' noise and L1
    # normalisation differ.
    one_shard = RECORDED["history"][0]["train_loss"]
    assert history[0]["train_loss"] != pytest.approx(one_shard, rel=1e-5)


def test_bench_train_times_the_step_against_the_previous_one():
    from microhook.train.bench import bench_train

    result = bench_train(repeats=2, samples="64", device="cpu", precision="fp32")
    assert result["mode"] == "step" and result["repeats"] == 2
    assert result["samples_per_s"] > 0 and result["previous_samples_per_s"] > 0
    assert result["speedup_median_of_pairs"] > 0


def test_bench_builds_a_method_from_its_registry_entry():
    from microhook.train.bench import bench_policy, bench_train

    # MicroACT-3D runs on the preset's CNN (its registry entry), not on the ViT.
    call = bench_policy(repeats=1, method="microact3d", device="cpu", precision="fp32")
    assert call["backbone"] == "efficientnet_lite0" and call["grid"] == [7, 7]
    step = bench_train(repeats=1, samples="32", method="microact3d", device="cpu", precision="fp32")
    assert step["feature_shape"] == [1280, 7, 7]
    with pytest.raises(ValueError, match="previous_frame_gap"):
        bench_train(repeats=1, samples="32", method="microhookact_t", device="cpu")
