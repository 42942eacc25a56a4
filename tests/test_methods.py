"""The method registry (``policy.methods``): every method's config per preset, pinned to
what ``microhook reproduce`` trained before the registry, the same whichever command
builds it; the report's labels and paper rows; what ``reproduce`` trains."""

from __future__ import annotations

import pytest

from microhook.policy.configuration_microhook import PRESETS
from microhook.policy.methods import BY_NAME, METHODS, MethodSpec, registered
from microhook.reproduce import (
    PipelineOptions,
    method_config,
    methods,
    trained_methods,
    training_order,
)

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
    ("cpu", "microhookact_t"): ("microhookact", *CPU_VIT),
    ("paper", "microhookact_t"): ("microhookact", *PAPER_VIT),
}
"""What ``microhook reproduce`` trained before the methods had a registry, and the methods
beyond the paper (``microhookact_t``: MicroHookACT with the previous frame, whose
``previous_frame_gap`` ``tests/test_previous_frame.py`` pins)."""


def test_every_registered_method_is_pinned_in_every_preset():
    assert set(CONFIGS) == {(p, m.name) for p in PRESETS for m in METHODS}


@pytest.mark.parametrize(("preset_name", "name"), list(CONFIGS))
def test_each_method_keeps_its_config_per_preset(preset_name, name):
    config = registered(name).config(preset_name)
    assert tuple(getattr(config, f) for f in FIELDS) == CONFIGS[preset_name, name]
    assert config.preset == preset_name
    assert method_config(name, preset_name) == config


@pytest.mark.parametrize(("preset_name", "name"), list(CONFIGS))
def test_train_builds_the_config_reproduce_trains(preset_name, name, monkeypatch, tmp_path):
    """``microhook train --method`` and ``microhook reproduce`` train the same policy
    (MicroACT-3D on the preset's CNN, not on its ViT)."""
    import microhook.train.trainer as trainer
    from microhook.cli import main

    trained = []

    def fake_train(config, *args, **kwargs):
        trained.append(config)
        return trainer.TrainResult(tmp_path, [], 0.0, 0.0, run_by_this_process=False)

    monkeypatch.setattr(trainer, "train", fake_train)
    argv = ["train", "--preset", preset_name, "--method", name]
    assert main([*argv, "--data", str(tmp_path), "--out", str(tmp_path / "run")]) == 0
    assert trained == [method_config(name, preset_name)]


def test_reproduce_trains_and_evaluates_what_it_did():
    """The lists (and their order) are part of every stage marker's scope."""
    plain, every = PipelineOptions(), PipelineOptions(all_methods=True)
    paper = ["microhookact", "microhookact_noadapt", "dinov3act", "microact3d", "hlf"]
    assert methods(plain) == trained_methods(plain) == training_order(plain) == ["microhookact"]
    assert methods(every) == paper
    assert trained_methods(every) == [*paper, "microhookact_cnn"]
    assert training_order(every) == [
        "hlf",
        "dinov3act",
        "microhookact",
        "microhookact_noadapt",
        "microact3d",
        "microhookact_cnn",
    ]


def test_report_labels_and_paper_rows():
    from microhook.evaluate.figures import table_one_rows, title

    overall = {"successes": 0, "rollouts": 30, "mean_time_s": None}
    rows = table_one_rows({m.name: {"overall": overall} for m in METHODS})
    quoted = [(r["label"], *r["cells"], r["time"]) for r in rows if r["kind"] == "paper"]
    assert quoted == [
        ("Ours (MicroHookACT) (paper)", "10/10", "5/5", "5/5", "5/5", "4/5", "29/30", "11.5"),
        ("Ours w/o Adapt. (paper)", "8/10", "1/5", "5/5", "3/5", "3/5", "20/30", "12.8"),
        ("DINOv3ACT (paper)", "5/10", "0/5", "3/5", "4/5", "3/5", "15/30", "11.7"),
        ("MicroACT-3D (paper)", "8/10", "1/5", "0/5", "2/5", "4/5", "15/30", "16.1"),
        ("HLF (paper)", "9/10", "2/5", "5/5", "4/5", "5/5", "25/30", "16.4"),
    ]
    assert (title("expert"), title("my_run")) == ("Scripted expert (reference)", "my_run")


def test_an_unknown_method_lists_the_registered_ones(capsys):
    from microhook.cli import main

    with pytest.raises(ValueError, match=r"method 'act': expected one of \['microhookact', "):
        registered("act")
    with pytest.raises(SystemExit):
        main(["train", "--method", "act", "--data", "d", "--out", "o"])
    assert "'microact3d'" in capsys.readouterr().err


def test_a_method_changing_a_preset_needs_every_preset():
    partial = MethodSpec("partial", "Partial", preset_changes={"cpu": {"dim": 64}})
    assert partial.config("cpu").dim == 64
    with pytest.raises(ValueError, match=r"field 'preset_changes' has no entry for preset 'paper'"):
        partial.config("paper")


def test_every_registered_model_is_built():
    """A registry entry without model code fails here, not in a silent fallback."""
    from microhook.policy.modeling_microhook import MODELS, build_model

    assert {m.model or m.name for m in METHODS} <= set(MODELS)
    with pytest.raises(ValueError, match=r"config field 'method': expected one of \["):
        build_model(BY_NAME["microhookact"].config("cpu").replace(method="act"), 8, (4, 4))
