"""Typed config sections: a YAML mapping → a frozen dataclass, unknown keys rejected.

Every section of a study config (``data:``, ``train:``, ``eval:``, ...) is a frozen dataclass;
:func:`section_from_dict` builds one from a mapping, turning lists into tuples where the field
is a tuple, recursing into dataclass-typed fields, and refusing keys the dataclass does not
have, with the list of the valid ones (a typo never silently does nothing), and values of the
wrong type or non-finite numbers for ``int`` / ``float`` / ``bool`` / ``str`` fields (an
``int`` is a valid ``float``).

Example:
    >>> from dataclasses import dataclass
    >>> from dell_rl.data.sections import section_from_dict
    >>> @dataclass(frozen=True)
    ... class Eval:
    ...     routes_per_ability: int = 10
    ...     seed: int = 0
    >>> section_from_dict(Eval, {"seed": 3}, "eval")
    Eval(routes_per_ability=10, seed=3)
    >>> section_from_dict(Eval, {"routes": 3}, "eval")
    Traceback (most recent call last):
    ...
    ValueError: unknown key(s) in eval: routes; valid keys: routes_per_ability, seed
    >>> section_from_dict(Eval, {"seed": "3"}, "eval")
    Traceback (most recent call last):
    ...
    ValueError: eval.seed must be an int, got '3' (str)
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any

__all__ = ["section_from_dict", "section_to_dict"]


def section_from_dict(cls: type, values: Mapping[str, Any] | None, name: str) -> Any:
    """``cls(**values)`` after checking the keys; ``name`` is the section's path for errors."""
    if values is None:
        values = {}
    if not isinstance(values, Mapping):
        raise ValueError(f"{name} must be a mapping, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in values if k not in fields)
    if unknown:
        raise ValueError(
            f"unknown key(s) in {name}: {', '.join(unknown)}; valid keys: {', '.join(fields)}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in values.items():
        hint = hints.get(key)
        if dataclasses.is_dataclass(hint):
            value = section_from_dict(hint, value, f"{name}.{key}")
        elif isinstance(value, list) and typing.get_origin(hint) is tuple:
            value = tuple(value)
        else:
            _check_type(value, hint, f"{name}.{key}")
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ValueError(f"{name}: {err}") from err


_SCALARS = {bool: "a bool (true / false)", int: "an int", float: "a number", str: "a string"}


def _check_type(value: Any, hint: Any, name: str) -> None:
    """Refuse a value of the wrong scalar type, or a NaN / inf number (other hints pass)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value}")
    options = typing.get_args(hint) if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union else (hint,)
    if value is None and type(None) in options:
        return
    scalars = [t for t in options if t in _SCALARS]
    if not scalars or len(scalars) != len([t for t in options if t is not type(None)]):
        return  # not a plain scalar field: the dataclass checks it
    ok = any(type(value) is t or (t is float and type(value) is int) for t in scalars)
    if not ok:
        raise ValueError(f"{name} must be {' or '.join(_SCALARS[t] for t in scalars)}, got {value!r} "
                         f"({type(value).__name__})")


def section_to_dict(section: Any) -> dict[str, Any]:
    """The YAML-friendly mapping of a section (tuples become lists)."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, Mapping):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(section)
