"""A benchmark's options checked once, against the fields of the class that takes them.

``--option KEY=VALUE`` values arrive as int, float, ``None`` or str (``fleetmerge.cli.options``);
:func:`check_options` refuses a key the class does not take and a value its field's type does not
admit, naming both, before anything is built. Values are checked, not converted, so a run's
configuration (and the dataset cache keys derived from it) stays what the user wrote: an int is a
valid float, and 0 or 1 a valid bool.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import fields
from typing import Any, Literal, Union


def option_fields(cls: type, fixed: Iterable[str] = ()) -> dict[str, Any]:
    """The options ``cls`` takes (its init fields less ``fixed`` and private ones) and their types."""
    hints = typing.get_type_hints(cls)
    skip = set(fixed)
    return {
        f.name: hints[f.name]
        for f in fields(cls)
        if f.init and not f.name.startswith("_") and f.name not in skip
    }


def check_options(cls: type, options: Mapping[str, Any], owner: str, fixed: Iterable[str] = ()) -> None:
    """Raise ``ValueError`` for an option ``cls`` does not take or a value of the wrong type."""
    known = option_fields(cls, fixed)
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"{owner} has no options {unknown}; it knows {sorted(known)}")
    for key, value in options.items():
        if not admits(known[key], value):
            raise ValueError(f"{owner} option {key} must be {describe(known[key])}, got {value!r}")


def admits(hint: Any, value: Any) -> bool:
    """Whether ``value`` is a valid value of the type ``hint`` (types it does not know: yes)."""
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        return any(admits(arg, value) for arg in typing.get_args(hint))
    if origin is Literal:
        return value in typing.get_args(hint)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool) or (type(value) is int and value in (0, 1))
    if hint is int:
        return type(value) is int
    if hint is float:
        return type(value) in (int, float)
    if hint is str:
        return isinstance(value, str)
    return True


def describe(hint: Any) -> str:
    """``hint`` in words: ``an int``, ``a float or none``, ``one of ['ppo', 'reinforce']``."""
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        return " or ".join(describe(arg) for arg in typing.get_args(hint))
    if origin is Literal:
        return f"one of {list(typing.get_args(hint))}"
    names = {bool: "0 or 1", int: "an int", float: "a number", str: "a string", type(None): "none"}
    return names.get(hint, str(hint))
