"""--set KEY=VALUE overrides: types are kept, bad keys and values name the field."""

import argparse

import pytest
from hypothesis import given
from hypothesis import strategies as st

from microhook.demo.corrections import InterventionConfig
from microhook.overrides import add_override_argument, parse_overrides
from microhook.policy.configuration_microhook import preset


def test_overrides_keep_the_field_types():
    config = parse_overrides(preset("cpu"), ["epochs=25", "lr=0.001", "backbone=dinov2_vits14"])
    assert (config.epochs, config.lr, config.backbone) == (25, 0.001, "dinov2_vits14")
    rules = parse_overrides(InterventionConfig(), ["misaligned_um=9", "max_cycles=40"])
    assert rules.misaligned_um == 9.0 and isinstance(rules.misaligned_um, float)
    assert rules.max_cycles == 40 and rules.stall_cycles == InterventionConfig().stall_cycles


@given(st.floats(allow_nan=False, allow_infinity=False, width=32))
def test_any_float_value_round_trips(value):
    assert parse_overrides(InterventionConfig(), [f"stall_um={value!r}"]).stall_um == value


@pytest.mark.parametrize(
    ("pair", "message"),
    [
        ("nosuch=1", "KEY one of"),
        ("misaligned_um", "KEY one of"),
        ("stall_cycles=2.5", "stall_cycles: expected a int"),
        ("misaligned_um=far", "misaligned_um: expected a float"),
    ],
)
def test_bad_overrides_name_the_field(pair, message):
    with pytest.raises(ValueError, match=message):
        parse_overrides(InterventionConfig(), [pair])


def test_the_set_option_collects_every_pair_in_order():
    parser = argparse.ArgumentParser()
    add_override_argument(parser, "override a field")
    assert parser.parse_args([]).set == []
    args = parser.parse_args(["--set", "epochs=3", "--set", "lr=0.1", "--set", "epochs=4"])
    assert parse_overrides(preset("cpu"), args.set).epochs == 4
