"""``--set KEY=VALUE`` overrides of a dataclass config, shared by the commands that take them."""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any, TypeVar

Config = TypeVar("Config")


def parse_overrides(config: Config, pairs: list[str], option: str = "--set") -> Config:
    """``config`` with ``key=value`` overrides applied (JSON values, or plain strings);
    an unknown key or a value of another type is a ValueError naming ``option`` and the
    field."""
    fields = {f.name for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    changes: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or key not in fields:
            raise ValueError(
                f"{option} {pair!r}: expected KEY=VALUE with KEY one of {sorted(fields)}"
            )
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        current = getattr(config, key)
        if current is not None and not isinstance(value, type(current)):
            if isinstance(current, float) and isinstance(value, int):
                value = float(value)
            else:
                raise ValueError(
                    f"{option} {key}: expected a {type(current).__name__}, got {raw!r}"
                )
        changes[key] = value
    return dataclasses.replace(config, **changes)  # type: ignore[type-var]


def add_override_argument(parser: argparse.ArgumentParser, help: str) -> None:
    """The repeatable ``--set KEY=VALUE`` option, collected into ``args.set``."""
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help)
