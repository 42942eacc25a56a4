"""The methods: every policy ``microhook`` trains, each declared once in ``METHODS``.

An entry says what a method is called (its run name and ``--method`` value), its label
in tables, what it changes in each preset, its row of the paper's Table I and when
``microhook reproduce`` trains it. ``microhook train --method``, ``microhook reproduce``,
the report and ``microhook bench flops`` all read it, so a method trains on the same
config whichever command trains it. The model code lives in ``modeling_microhook``;
adding a method is its model code plus one entry here (docs/policy.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from microhook.policy.configuration_microhook import CNN_BACKBONE, PRESETS, PolicyConfig, preset

Reproduce = Literal["always", "all_methods", "table_ii", "never"]
"""When ``microhook reproduce`` trains a method: ``always`` (and evaluates it);
``all_methods``: with ``--all-methods`` (and evaluates it); ``table_ii``: with
``--all-methods``, for Table II only (not evaluated); ``never``: only ``microhook train
--method`` trains it (a method beyond the paper)."""


@dataclass(frozen=True)
class PaperRow:
    """A method's row of the paper's Table I."""

    successes: tuple[int, int, int, int, int]
    """Successes on Standard, Hard Position, New Background, New Angle and New FME (of
    10, 5, 5, 5 and 5 rollouts)."""
    overall: int
    """Successes of the 30 rollouts."""
    time_s: float
    """Mean time of the successful rollouts (s)."""


@dataclass(frozen=True)
class MethodSpec:
    """One method: its name, label, per-preset config changes and place in the paper."""

    name: str
    """Run name and ``--method`` value."""
    label: str
    """Name in tables and figures."""
    model: str | None = None
    """``PolicyConfig.method``: the model ``modeling_microhook.build_model`` builds
    (None: ``name``); another method's when this one is that model on other settings."""
    preset_changes: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Per preset, the config fields the method changes (empty: none in any preset; else
    every preset needs an entry, so a new preset cannot silently keep the default)."""
    paper_row: PaperRow | None = None
    """Its row of the paper's Table I (None: the paper has none)."""
    reproduce: Reproduce = "never"
    """When ``microhook reproduce`` trains it (``Reproduce``)."""
    train_slowness: int = 0
    """Rank of its training time among the methods (higher: slower; raw-token methods
    attend over 256 tokens, MicroHookACT over 89, the CNN maps are 7x7). Trainings side
    by side start the slowest first, so that the last to finish are short."""

    def config(self, preset_name: str) -> PolicyConfig:
        """The preset with this method's model and changes."""
        base = preset(preset_name)
        if self.preset_changes and preset_name not in self.preset_changes:
            raise ValueError(
                f"method {self.name!r}: field 'preset_changes' has no entry for preset "
                f"{preset_name!r} (expected one for each of {sorted(PRESETS)})"
            )
        changes = self.preset_changes.get(preset_name, {})
        return base.replace(method=self.model or self.name, **changes)


# The order is reproduce's: of its trainings, tables and the method lists of the stage
# scopes it records (another order would rerun finished stages).
METHODS: tuple[MethodSpec, ...] = (
    MethodSpec(
        "microhookact",
        "Ours (MicroHookACT)",
        paper_row=PaperRow((10, 5, 5, 5, 4), 29, 11.5),
        reproduce="always",
        train_slowness=2,
    ),
    MethodSpec(
        "microhookact_noadapt",
        "Ours w/o Adapt.",
        paper_row=PaperRow((8, 1, 5, 3, 3), 20, 12.8),
        reproduce="all_methods",
        train_slowness=1,
    ),
    MethodSpec(
        "dinov3act",
        "DINOv3ACT",
        paper_row=PaperRow((5, 0, 3, 4, 3), 15, 11.7),
        reproduce="all_methods",
        train_slowness=3,
    ),
    MethodSpec(
        "microact3d",
        "MicroACT-3D",
        preset_changes=CNN_BACKBONE,
        paper_row=PaperRow((8, 1, 0, 2, 4), 15, 16.1),
        reproduce="all_methods",
    ),
    MethodSpec(
        "hlf",
        "HLF",
        paper_row=PaperRow((9, 2, 5, 4, 5), 25, 16.4),
        reproduce="all_methods",
        train_slowness=4,
    ),
    MethodSpec(
        "microhookact_cnn",
        "Ours (MicroHookACT) on the preset's CNN",
        model="microhookact",
        preset_changes=CNN_BACKBONE,
        reproduce="table_ii",
    ),
    MethodSpec(
        "microhookact_t",
        "Ours+prev. frame (MicroHookACT-T, not in the paper)",
        model="microhookact",
        # The frame of the previous policy call: its features are computed already.
        preset_changes={
            name: {"previous_frame_gap": config.executed_steps} for name, config in PRESETS.items()
        },
        reproduce="never",
    ),
)
BY_NAME: dict[str, MethodSpec] = {m.name: m for m in METHODS}


def registered(name: str) -> MethodSpec:
    """The registered method ``name``; a ValueError lists the registered ones."""
    if name not in BY_NAME:
        raise ValueError(f"method {name!r}: expected one of {list(BY_NAME)}")
    return BY_NAME[name]
