"""Feature cache: hits do not run the backbone; every key ingredient invalidates."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from microhook.data.augment import AugmentedFrames, AugmentSpec
from microhook.data.feature_cache import ArrayFrames, ConcatenatedFeatures, FeatureCache
from microhook.policy.backbones import Backbone, build_backbone

SIZE = 64


def _frames(count: int = 5, seed: int = 0) -> ArrayFrames:
    rng = np.random.default_rng(seed)
    return ArrayFrames(rng.integers(0, 256, size=(count, 80, 80, 3), dtype=np.uint8))


class Brightened:
    """An augmentation copy: another frames source with its own content hash."""

    def __init__(self, base: ArrayFrames, offset: int, copy: int) -> None:
        self.base, self.offset, self.copy = base, offset, copy

    def __len__(self) -> int:
        return len(self.base)

    def content_hash(self) -> str:
        return f"{self.base.content_hash()}+brighten{self.offset}#{self.copy}"

    def __getitem__(self, index: int) -> np.ndarray:
        return np.clip(self.base[index].astype(int) + self.offset, 0, 255).astype(np.uint8)


def _counted(backbone: Backbone) -> list[int]:
    calls: list[int] = []
    backbone.register_forward_hook(lambda _m, inputs, _o: calls.append(len(inputs[0])))
    return calls


def _resnet(**options) -> Backbone:
    return build_backbone("resnet18", random_weights=True, input_size=SIZE, **options)


def _entries(cache: FeatureCache) -> list[str]:
    return sorted(p.name for p in cache.root.iterdir())


def test_miss_computes_once_then_hits_without_the_backbone(tmp_path):
    cache = FeatureCache(tmp_path)
    frames = _frames(5)
    backbone = _resnet()
    calls = _counted(backbone)
    first = cache.get_or_compute(backbone, frames, {"augmentation": None}, batch_size=2)
    assert calls == [2, 2, 1]
    assert isinstance(first, np.memmap) and first.dtype == np.float16
    assert first.shape == (5, 512, 2, 2)
    with torch.no_grad():
        direct = backbone(torch.from_numpy(frames.frames).permute(0, 3, 1, 2)).numpy()
    calls.clear()
    np.testing.assert_allclose(first, direct, rtol=2e-3, atol=2e-3)

    again = cache.get_or_compute(backbone, frames, {"augmentation": None})
    assert calls == []
    np.testing.assert_array_equal(again, first)
    [entry] = _entries(cache)
    assert sorted(p.name for p in (tmp_path / entry).iterdir()) == [
        "features.npy",
        "manifest.json",
    ]
    manifest = json.loads((tmp_path / entry / "manifest.json").read_text())
    assert manifest["key"] == entry == cache.key(backbone, frames, {"augmentation": None})
    assert manifest["backbone"]["weights_id"] == "random:0"
    assert manifest["shape"] == [5, 512, 2, 2]
    np.testing.assert_array_equal(cache.open(entry), first)


@pytest.mark.parametrize(
    "change", ["backbone", "weights", "block", "augmentation", "copy", "content", "dtype"]
)
def test_each_key_ingredient_invalidates(tmp_path, change):
    frames = _frames(3)
    extra = {"augmentation": {"jitter": 0.1}, "copy": 0}
    cache = FeatureCache(tmp_path)
    cache.get_or_compute(_resnet(), frames, extra, progress=False)

    backbone = _resnet()
    if change == "backbone":
        backbone = build_backbone("efficientnet_lite0", input_size=SIZE)
    elif change == "weights":
        backbone = _resnet(seed=1)
    elif change == "block":
        backbone = _resnet(block=3)
    elif change == "augmentation":
        extra = {"augmentation": {"jitter": 0.2}, "copy": 0}
    elif change == "copy":
        frames = Brightened(frames, offset=20, copy=1)
    elif change == "content":
        changed = frames.frames.copy()
        changed[0, 0, 0, 0] ^= 1
        frames = ArrayFrames(changed)
    elif change == "dtype":
        cache = FeatureCache(tmp_path, dtype="float32")
    calls = _counted(backbone)
    features = cache.get_or_compute(backbone, frames, extra, progress=False)
    assert sum(calls) == 3
    assert features.shape == (3, backbone.out_channels, *backbone.grid_size())
    assert len(_entries(cache)) == 2


def test_vit_stride_and_input_size_are_part_of_the_key(tmp_path):
    cache = FeatureCache(tmp_path)
    frames = _frames(2)
    vit = build_backbone("dinov2_vits14", random_weights=True, input_size=56)
    denser = build_backbone("dinov2_vits14", random_weights=True, input_size=56, stride=7)
    larger = build_backbone("dinov2_vits14", random_weights=True, input_size=70)
    keys = {cache.key(b, frames) for b in (vit, denser, larger)}
    assert len(keys) == 3
    assert cache.get_or_compute(denser, frames, progress=False).shape == (2, 384, 7, 7)


def test_a_failed_computation_leaves_no_entry_and_no_temp_files(tmp_path):
    class Broken(ArrayFrames):
        def __getitem__(self, index: int) -> np.ndarray:
            if index == 3:
                raise OSError("frame 3 unreadable")
            return super().__getitem__(index)

    cache = FeatureCache(tmp_path)
    frames = Broken(_frames(5).frames)
    with pytest.raises(OSError, match="frame 3"):
        cache.get_or_compute(_resnet(), frames, batch_size=2, progress=False)
    assert _entries(cache) == []
    assert cache.open(cache.key(_resnet(), frames)) is None


def test_learnable_backbones_and_bad_frames_are_refused(tmp_path):
    cache = FeatureCache(tmp_path)
    with pytest.raises(ValueError, match="learnable"):
        cache.get_or_compute(_resnet(learnable=True), _frames(2))
    with pytest.raises(ValueError, match="uint8"):
        ArrayFrames(np.zeros((2, 8, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="no frames"):
        cache.get_or_compute(_resnet(), ArrayFrames(np.zeros((0, 8, 8, 3), dtype=np.uint8)))


def test_default_root_is_the_user_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROHOOK_CACHE", str(tmp_path))
    assert FeatureCache().root == tmp_path / "features"


@settings(max_examples=40, deadline=None)
@given(
    lengths=st.lists(st.integers(0, 6), min_size=1, max_size=5).filter(lambda n: sum(n) > 0),
    data=st.data(),
)
def test_concatenated_features_index_like_the_stacked_array(lengths, data):
    rng = np.random.default_rng(len(lengths))
    parts = [rng.normal(size=(n, 2, 3, 3)).astype(np.float16) for n in lengths]
    stacked = np.concatenate(parts)
    joined = ConcatenatedFeatures(parts)
    rows = np.array(data.draw(st.lists(st.integers(0, len(stacked) - 1), max_size=12)), int)
    assert len(joined) == len(stacked) and joined.shape == stacked.shape
    np.testing.assert_array_equal(joined[rows], stacked[rows])
    np.testing.assert_array_equal(joined[len(stacked) - 1], stacked[-1])
    np.testing.assert_array_equal(np.asarray(joined), stacked)
    with pytest.raises(IndexError, match="outside"):
        joined[np.array([len(stacked)])]


def test_concatenated_features_refuse_mismatched_parts():
    with pytest.raises(ValueError, match="differ"):
        ConcatenatedFeatures([np.zeros((2, 4, 3, 3)), np.zeros((2, 5, 3, 3))])
    with pytest.raises(ValueError, match="no feature"):
        ConcatenatedFeatures([])


def test_augmented_copies_differ_between_sources_and_repeat_within_one():
    first, second = _frames(3, seed=1), _frames(3, seed=2)
    second.frames[0] = first.frames[0]  # the same image at index 0 of two sources
    spec = AugmentSpec()
    a, b = AugmentedFrames(first, spec, 1), AugmentedFrames(second, spec, 1)
    assert not np.array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[0], AugmentedFrames(first, spec, 1)[0])
