"""Config fields that carry their own bounds, and the one check that enforces them.

A field declared with `number`, `pair` or `choice` says in its metadata which values it takes;
`check_fields` walks a (nested) dataclass and refuses the first value outside them with a
`ConfigError` of one line that names the dotted key. Cross-field rules (a floor under a start
value, say) stay next to the dataclass that owns them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from lcbench.errors import ConfigError


def number(default: float, low: float, high: float, *, open_low: bool = False, doc: str = ""):
    """A finite number in [low, high] ((low, high] with open_low)."""
    return dataclasses.field(default=default, metadata={"range": (low, high, open_low), "doc": doc})


def pair(default: Sequence[float], low: float, high: float, doc: str = ""):
    """Two finite numbers [a, b] with low <= a < b <= high."""
    return dataclasses.field(
        default_factory=lambda: list(default), metadata={"pair": (low, high), "doc": doc}
    )


def choice(default: str, options: Sequence[str], doc: str = ""):
    """One of `options`."""
    return dataclasses.field(default=default, metadata={"choices": tuple(options), "doc": doc})


def fail(key: str, value: Any, why: str) -> None:
    raise ConfigError(f"{key}={value!r}: {why}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_number(key: str, value: Any, low: float, high: float, open_low: bool) -> None:
    if not _is_number(value):
        fail(key, value, "expected a number")
    if not math.isfinite(value):
        fail(key, value, "must be finite")
    if low == high and value != low:
        fail(key, value, f"only {_text(low)} is supported")
    below = value <= low if open_low else value < low
    if below or value > high:
        fail(key, value, f"must be in {'(' if open_low else '['}{_text(low)}, {_text(high)}]")


def _text(bound: float) -> str:
    return str(int(bound)) if float(bound).is_integer() else f"{bound:g}"


def check_fields(obj: Any, prefix: str = "", recurse: bool = True) -> None:
    """Refuse the first field of `obj` (and of the dataclasses it holds, with `recurse`) whose
    value its metadata does not allow."""
    for f in dataclasses.fields(obj):
        key, value = f"{prefix}{f.name}", getattr(obj, f.name)
        meta = f.metadata
        if dataclasses.is_dataclass(value):
            if recurse:
                check_fields(value, f"{key}.")
        elif "range" in meta:
            _check_number(key, value, *meta["range"])
        elif "pair" in meta:
            low, high = meta["pair"]
            if not isinstance(value, (list, tuple)) or len(value) != 2:
                fail(key, value, "expected two numbers [low, high]")
            for v in value:
                _check_number(key, v, low, high, False)
            if not value[0] < value[1]:
                fail(key, value, "expected low < high")
        elif "choices" in meta and value not in meta["choices"]:
            fail(key, value, f"expected one of {', '.join(meta['choices'])}")
