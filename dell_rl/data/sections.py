"""Typed config sections: a YAML mapping → a frozen dataclass, unknown keys rejected.

Every section of a study config (``data:``, ``train:``, ``eval:``, ...) is a frozen dataclass;
:func:`section_from_dict` builds one from a mapping, turning lists into tuples where the field
is a tuple, recursing into dataclass-typed fields, and refusing keys the dataclass does not
have, with the list of the valid ones (a typo never silently does nothing).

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
"""

from __future__ import annotations

import dataclasses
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
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ValueError(f"{name}: {err}") from err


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
