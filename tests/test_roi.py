"""MicroHookACT's local tokens from the full-resolution ROI (policy.roi): the crop is cut
at the locator's attention peak, its cache key names the locator and the crop, the grid
default is unchanged, and a ROI run trains, saves and acts without the locator's
directory."""

import json
import shutil

import numpy as np
import pytest
import torch
from torch import nn

from microhook.data.dataset import DatasetConfig, EpisodeDataset, NormStats
from microhook.data.feature_cache import ArrayFrames, ConcatenatedFeatures, FeatureCache
from microhook.evaluate.cluster import pack_run
from microhook.evaluate.rollout import RolloutConfig
from microhook.evaluate.runner import ControllerSpec, make_controller, run_rollouts
from microhook.policy.acgl import centred_crop, modulation_weights
from microhook.policy.attention import ObjectAttention
from microhook.policy.backbones import backbone_for
from microhook.policy.configuration_microhook import PolicyConfig, preset
from microhook.policy.inference import Policy
from microhook.policy.modeling_microhook import build_model
from microhook.policy.roi import (
    LOCATOR_DIR,
    LOCATOR_FILES,
    Locator,
    RoiCropper,
    RoiCrops,
    TokenGeometry,
    check_roi_config,
    crop_boxes,
    roi_backbone_for,
    roi_grid_side,
)
from microhook.train.trainer import (
    LossModule,
    SplitData,
    SplitFrames,
    cached_features,
    feature_sources,
    roi_cached_features,
    split_loss,
    train,
)

SMALL = PolicyConfig(dim=32, heads=4, feedforward=64, latent_dim=8, dropout=0.0, local_size=5)
CPU = TokenGeometry(patch=14, stride=14, input_size=224)  # the cpu preset's global pass


def test_crop_boxes_centre_the_peak_tokens_patch_and_stay_inside_the_frame():
    peaks = torch.tensor([[8.5, 3.5], [0.5, 15.5], [15.5, 0.5]])
    boxes = crop_boxes(peaks, CPU, (384, 384), 112)
    # token (8, 3): patch [112, 126) x [42, 56) of 224 px, centre (119, 49) -> x 384/224
    centre = np.array([119.0, 49.0]) * 384 / 224
    np.testing.assert_allclose(boxes[0].numpy() + 56, centre, atol=0.5)
    # the corners' crops are moved inside the frame
    assert boxes[1].tolist() == [0, 384 - 112]
    assert boxes[2].tolist() == [384 - 112, 0]
    # the paper's geometry (patch 16, stride 8, 384 px: no resize): token 23 is at 192 px
    paper = TokenGeometry(patch=16, stride=8, input_size=384)
    assert crop_boxes(torch.tensor([[23.5, 0.5]]), paper, (384, 384), 112).tolist() == [[136, 0]]
    with pytest.raises(ValueError, match=r"'roi_crop_px'.*400 px"):
        crop_boxes(peaks, CPU, (384, 384), 400)


class _PeakAt(ObjectAttention):
    """An object attention whose map is one-hot at a chosen token per row."""

    def __init__(self, dim: int, tokens: list[int]) -> None:
        super().__init__(dim)
        self.tokens = tokens

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        attn = torch.zeros(tokens.shape[:2])
        attn[torch.arange(len(tokens)), self.tokens] = 1.0
        return attn, torch.zeros(len(tokens), self.dim)


class _Pixels(nn.Module):
    """A stand-in crop backbone that returns its input crops."""

    mean_px = torch.zeros(1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return images


def test_the_crop_is_cut_at_the_locators_peak_in_training_and_inference():
    config = SMALL.replace(local_source="roi", roi_locator="unused", roi_crop_px=112)
    locator = Locator(SMALL, in_channels=8, identity="test")
    cells = [3 * 16 + 8, 15 * 16 + 0]  # token (x 8, y 3), and the bottom-left corner
    locator.attention = _PeakAt(SMALL.dim, cells)
    global_backbone = backbone_for(preset("cpu").replace(random_backbone=True))
    cropper = RoiCropper(config, locator, global_backbone, _Pixels())
    # A frame whose pixels hold their own coordinates: a crop shows where it was cut.
    ys, xs = np.mgrid[0:384, 0:384]
    frames = np.stack([xs % 256, ys % 256, (xs // 256) * 16 + ys // 256], -1)
    frames = np.repeat(frames[None].astype(np.uint8), 2, axis=0)
    features = torch.randn(2, 8, 16, 16)
    images = torch.from_numpy(frames).permute(0, 3, 1, 2)
    crops = cropper(images, features)
    x0, y0 = (round(v - 56) for v in np.array([119.0, 49.0]) * 384 / 224)
    torch.testing.assert_close(crops[0], images[0, :, y0 : y0 + 112, x0 : x0 + 112])
    torch.testing.assert_close(crops[1], images[1, :, 384 - 112 :, :112])  # clamped
    # The cached path cuts the same crops from the cached global features.
    [[(source, extra)]] = cropper.crop_sources(
        [[(ArrayFrames(frames), {"augment": None})]],
        [ConcatenatedFeatures([features.numpy().astype(np.float16)])],
        progress=False,
    )
    assert extra["roi"]["boxes"] == [[x0, y0], [0, 384 - 112]]
    for i in range(2):
        np.testing.assert_array_equal(source[i], crops[i].permute(1, 2, 0).numpy())


def _locator(seed: int) -> Locator:
    torch.manual_seed(seed)
    return Locator.from_state(SMALL, Locator(SMALL, 384, "").state_dict(), 384, "test")


def test_the_cache_key_changes_with_the_locator_and_the_crop_size(tmp_path):
    cache = FeatureCache(tmp_path)
    frames = ArrayFrames(np.zeros((2, 384, 384, 3), np.uint8))
    boxes = np.zeros((2, 2), np.int64)
    base = SMALL.replace(local_source="roi", roi_locator="unused", random_backbone=True)

    backbones = {px: roi_backbone_for(base.replace(roi_crop_px=px)) for px in (56, 112)}

    def key(locator: Locator, crop_px: int) -> str:
        crops = RoiCrops(frames, boxes, crop_px)
        extra = crops.key_extra({"augment": None}, locator.identity)
        return cache.key(backbones[crop_px], crops, extra)

    first, second = _locator(0), _locator(1)
    assert first.identity != second.identity
    assert key(first, 112) == key(_locator(0), 112)  # the same locator: a cache hit
    assert len({key(first, 112), key(second, 112), key(first, 56)}) == 3
    # ... and with the place of any one crop
    moved = RoiCrops(frames, np.array([[0, 0], [1, 0]]), 112)
    extra = moved.key_extra({"augment": None}, first.identity)
    assert cache.key(backbones[112], moved, extra) != key(first, 112)


def test_the_grid_default_builds_the_model_it_always_built():
    """local_source 'grid' (the default, and what an older config loads as): the same
    parameters, and tokens that are the paper's ACGL of F = H * A at the crop centre."""
    saved = json.loads(SMALL.to_json())
    for field in ("local_source", "roi_locator", "roi_crop_px"):
        del saved[field]
    old = PolicyConfig.from_json(json.dumps(saved))
    assert old == SMALL and SMALL.local_source == "grid"
    torch.manual_seed(0)
    model = build_model(SMALL, 24, (16, 16))
    assert not [name for name in model.state_dict() if "roi" in name]
    visual = model.visual
    features = torch.randn(3, 24, 16, 16)
    out = visual(features)
    h = visual.proj(features)
    attn, slot = visual.attention(h.flatten(2).transpose(1, 2))
    attentive = h * attn.view(-1, 1, 16, 16)
    centre = visual.crop_centre(attn, 16, 16)
    window = centred_crop(attentive, centre, 16)
    coarse = torch.nn.functional.adaptive_avg_pool2d(window, 8).flatten(2).transpose(1, 2)
    fine = centred_crop(attentive, centre, 5).flatten(2).transpose(1, 2)
    w_g, w_l = modulation_weights(visual.progress(slot), SMALL.delta, SMALL.tau)
    expected = torch.cat(
        [
            w_g[:, None, None] * (coarse + visual.acgl.global_pos),
            w_l[:, None, None] * (fine + visual.acgl.local_pos),
        ],
        1,
    )
    torch.testing.assert_close(out.tokens, expected)


def test_the_roi_model_reads_its_local_tokens_from_the_crop():
    config = SMALL.replace(local_source="roi")
    torch.manual_seed(0)
    model = build_model(config, 24, (16, 16))
    torch.manual_seed(0)
    grid = build_model(SMALL, 24, (16, 16))
    # The visual module starts as the grid model's, plus the crop's projection.
    roi_state, grid_state = model.visual.state_dict(), grid.visual.state_dict()
    assert sorted(roi_state) == sorted([*grid_state, "roi_proj.weight", "roi_proj.bias"])
    for name, tensor in grid_state.items():
        torch.testing.assert_close(roi_state[name], tensor)
    features, crop = torch.randn(2, 24, 16, 16), torch.randn(2, 24, 15, 15)
    visual = model.visual
    out = visual(features, crop)
    _, slot = visual.attention(visual.proj(features).flatten(2).transpose(1, 2))
    h = visual.roi_proj(crop)
    a = visual.attention.attend(slot, h.flatten(2).transpose(1, 2)).view(2, 1, 15, 15)
    expected = (h * a)[:, :, 5:10, 5:10].flatten(2).transpose(1, 2) + visual.acgl.local_pos
    torch.testing.assert_close(out.local_tokens, expected)
    torch.testing.assert_close(out.tokens[:, :64], visual(features, crop * 2).tokens[:, :64])
    with pytest.raises(ValueError, match="local_features"):
        visual(features)
    with pytest.raises(ValueError, match=r"'local_source'.*'dinov3act'"):
        build_model(config.replace(method="dinov3act"), 24, (16, 16))
    with pytest.raises(ValueError, match=r"'local_source'.*'grid', 'roi'.*'crop'"):
        build_model(SMALL.replace(local_source="crop"), 24, (16, 16))


def test_roi_configs_that_cannot_work_are_refused_by_field():
    config = preset("cpu").replace(local_source="roi", roi_locator="run")
    check_roi_config(config)
    assert roi_grid_side(config) == 15  # 112 px at stride 7
    for changes, field in (
        ({"roi_locator": None}, "roi_locator"),
        ({"roi_crop_px": 100}, "roi_crop_px"),
        ({"local_size": 17}, "local_size"),
        ({"method": "hlf"}, "local_source"),
        ({"backbone": "efficientnet_lite0"}, "backbone"),
    ):
        with pytest.raises(ValueError, match=f"'{field}'"):
            check_roi_config(config.replace(**changes))
    # The crop moves with the locator's peak: no change of its map since a previous frame.
    with pytest.raises(ValueError, match=r"'local_source' and 'previous_frame_gap'.* got 2"):
        check_roi_config(config.replace(previous_frame_gap=2))


# The trainer tests' tiny ViT (tests/test_train.py); the crop: 56 px at stride 7, 7x7 tokens.
TINY = preset("cpu").replace(
    dim=32, feedforward=64, heads=4, epochs=1, batch_size=16, input_size=112
)


@pytest.mark.slow
def test_a_roi_run_trains_saves_and_acts_without_its_locators_directory(demos, tmp_path):
    from microhook.cli import main

    cache = FeatureCache()
    locator = tmp_path / "locator_run"
    train(TINY, demos, locator, cache=cache, progress=False, val_episodes=1)
    run = tmp_path / "roi_run"
    settings = ["dim=32", "feedforward=64", "epochs=1", "batch_size=16", "input_size=112"]
    settings += ["local_source=roi", f"roi_locator={locator}", "roi_crop_px=56"]
    command = ["train", "--data", str(demos), "--out", str(run), "--val-episodes", "1"]
    assert main([*command, *[a for pair in settings for a in ("--set", pair)]]) == 0
    config = PolicyConfig.load(run / "config.json")
    assert (config.local_source, config.roi_crop_px) == ("roi", 56)
    assert sorted(p.name for p in (run / LOCATOR_DIR).iterdir()) == sorted(LOCATOR_FILES)
    assert json.loads((run / "history.json").read_text())[0]["val_loss"] > 0

    # The crops' features the run trained on, as the cache holds them.
    config_data = DatasetConfig(val_episodes=1)
    train_set = EpisodeDataset(demos, "train", config_data)
    val_set = EpisodeDataset(demos, "val", config_data)
    sources = feature_sources(train_set, val_set, 0, 0)[-1:]
    backbone = backbone_for(config)
    [val_global] = cached_features(config, backbone, sources, cache, progress=False)
    policy_before = Policy.load(run)
    [val_local] = roi_cached_features(
        config, policy_before.roi, sources, [val_global], cache, progress=False
    )
    assert val_local.shape[1:] == (384, 7, 7)

    shutil.rmtree(locator)  # the run stands alone
    policy = Policy.load(run)
    image = val_set.frame(5)
    out = policy.predict_action_chunk({"image": image})
    assert out.chunk.shape == (TINY.chunk, 3) and np.isfinite(out.chunk).all()
    assert out.local_tokens.shape == (25, 32)
    # Inference crops the frame where the cached training crop was cut.
    with torch.inference_mode():
        x = torch.from_numpy(image).permute(2, 0, 1)[None]
        live = policy.roi(x, policy.backbone(x))[0].numpy()
    np.testing.assert_allclose(val_local[5].astype(np.float32), live, atol=2e-2, rtol=2e-3)
    # Training without the cache crops and runs the crop pass in the step: the same loss.
    stats = NormStats.load(run / "norm_stats.json")
    targets = val_set.targets()
    cached = SplitData(targets, stats, features=[val_global], local_features=[val_local])
    online = SplitData(targets, stats, frames=[SplitFrames([f for f, _ in sources[0]])])
    from_cache = split_loss(LossModule(policy.model), cached, 16)["loss"]
    in_step = split_loss(LossModule(policy.model, policy.backbone, policy.roi), online, 16)
    assert in_step["loss"] == pytest.approx(from_cache, rel=1e-2)
    # Closed-loop evaluation runs it as any run, and ships its locator to remote workers.
    controller, batch_size = make_controller(ControllerSpec("policy", str(run)), 1)
    [row] = run_rollouts(controller, [("standard", 100_000)], RolloutConfig(max_cycles=4), 1, None)
    assert row["cycles"] == 4 and batch_size == 1
    shipped = pack_run(ControllerSpec("policy", str(run))).files
    assert {f"{LOCATOR_DIR}/{name}" for name in LOCATOR_FILES} <= set(shipped)

    # A resumed run keeps its copy; a new one names the missing locator and the field.
    assert main([*command, "--resume", "--set", "epochs=2"]) == 0
    with pytest.raises(FileNotFoundError, match=f"'roi_locator'.*{locator}"):
        train(config, demos, tmp_path / "again", cache=cache, progress=False, val_episodes=1)


def test_a_locator_on_other_global_features_is_refused(demos, tmp_path):
    from microhook.policy.roi import read_locator_run

    locator = tmp_path / "locator_run"
    (locator / "best").mkdir(parents=True)
    (locator / "config.json").write_text(TINY.to_json())
    described = backbone_for(TINY).describe()
    (locator / "backbone.json").write_text(json.dumps(described | {"input_size": 224}))
    (locator / "best" / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match=r"backbone\.json: field 'input_size'.*'roi_locator'"):
        read_locator_run(locator, backbone_for(TINY))
    (locator / "config.json").write_text(TINY.replace(method="dinov3act").to_json())
    with pytest.raises(ValueError, match=r"config\.json: field 'method'"):
        read_locator_run(locator, backbone_for(TINY))
