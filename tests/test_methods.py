"""The methods' configs: what every method trains on per preset, pinned, so that a change
to how they are declared keeps them."""

from __future__ import annotations

import pytest

from microhook.reproduce import method_config

FIELDS = ("method", "backbone", "backbone_block", "backbone_stride", "input_size")
FIELDS += ("learnable_backbone", "dim", "local_size", "crop_centre", "epochs")
CPU_VIT = ("dinov2_vits14", 5, 14, 224, False, 128, 5, "peak", 14)
CPU_CNN = ("efficientnet_lite0", None, None, 224, False, 128, 5, "peak", 14)
PAPER_VIT = ("dinov3_vitb16", 5, 8, 384, False, 256, 11, "centroid", 100)
PAPER_CNN = ("resnet18", None, None, 384, True, 256, 11, "centroid", 100)
CONFIGS = {
    ("cpu", "microhookact"): ("microhookact", *CPU_VIT),
    ("cpu", "microhookact_noadapt"): ("microhookact_noadapt", *CPU_VIT),
    ("cpu", "dinov3act"): ("dinov3act", *CPU_VIT),
    ("cpu", "microact3d"): ("microact3d", *CPU_CNN),
    ("cpu", "hlf"): ("hlf", *CPU_VIT),
    ("cpu", "microhookact_cnn"): ("microhookact", *CPU_CNN),
    ("paper", "microhookact"): ("microhookact", *PAPER_VIT),
    ("paper", "microhookact_noadapt"): ("microhookact_noadapt", *PAPER_VIT),
    ("paper", "dinov3act"): ("dinov3act", *PAPER_VIT),
    ("paper", "microact3d"): ("microact3d", *PAPER_CNN),
    ("paper", "hlf"): ("hlf", *PAPER_VIT),
    ("paper", "microhookact_cnn"): ("microhookact", *PAPER_CNN),
}
"""What ``microhook reproduce`` trained before the methods had a registry."""


@pytest.mark.parametrize(("preset_name", "name"), list(CONFIGS))
def test_each_method_keeps_its_config_per_preset(preset_name, name):
    config = method_config(name, preset_name)
    assert tuple(getattr(config, f) for f in FIELDS) == CONFIGS[preset_name, name]
    assert config.preset == preset_name
