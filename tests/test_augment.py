"""Training augmentation: the colour filter scales each channel within its range, and
leaves the cache keys of runs without it as they were."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from microhook.data.augment import AugmentedFrames, AugmentSpec, augment
from microhook.data.feature_cache import ArrayFrames
from microhook.policy.configuration_microhook import PolicyConfig

# Every change off, so that what remains is the colour filter alone.
STILL = AugmentSpec(
    brightness=0.0,
    contrast=0.0,
    saturation=0.0,
    hue_deg=0.0,
    illumination=0.0,
    blur_probability=0.0,
    scale=0.0,
    translate_px=0.0,
)


def _grey(level: int = 200) -> np.ndarray:
    return np.full((32, 32, 3), level, dtype=np.uint8)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), strength=st.floats(0.05, 0.95))
def test_colour_filter_scales_each_channel_within_its_range(seed: int, strength: float) -> None:
    spec = dataclasses.replace(STILL, colour_filter=strength)
    out = augment(_grey(), spec, np.random.default_rng(seed)).astype(float)
    transmission = out.reshape(-1, 3).mean(0) / 200.0
    assert np.all(transmission >= 1.0 - strength - 0.01)
    assert np.all(transmission <= 1.0 + 0.01)
    assert np.ptp(out.reshape(-1, 3), axis=0).max() <= 1  # the same filter everywhere


def test_colour_filter_off_leaves_the_image_and_tints_it_when_on() -> None:
    image = _grey()
    np.testing.assert_array_equal(augment(image, STILL, np.random.default_rng(0)), image)
    spec = dataclasses.replace(STILL, colour_filter=0.8)
    tinted = [augment(image, spec, np.random.default_rng(s))[0, 0] for s in range(20)]
    # Hue rotation cannot tint a grey; the filter must, and differently per draw.
    assert max(float(np.ptp(pixel.astype(float))) for pixel in tinted) > 40
    assert len({tuple(pixel) for pixel in tinted}) > 10


def test_cache_keys_without_the_filter_are_unchanged_and_differ_with_it() -> None:
    frames = ArrayFrames(np.zeros((2, 8, 8, 3), dtype=np.uint8))
    off = AugmentedFrames(frames, AugmentSpec(), 1).key_extra()["augment"]
    assert "colour_filter" not in off
    assert off == {
        k: v for k, v in dataclasses.asdict(AugmentSpec()).items() if k != "colour_filter"
    }
    on = AugmentedFrames(frames, AugmentSpec(colour_filter=0.5), 1).key_extra()["augment"]
    assert on["colour_filter"] == 0.5


def test_a_config_saved_before_the_filter_loads_with_it_off() -> None:
    saved = json.loads(PolicyConfig().to_json())
    del saved["augment_colour_filter"]
    assert PolicyConfig.from_json(json.dumps(saved)).augment_colour_filter == 0.0
