"""``--set KEY=VALUE`` overrides of a nested config mapping: the one override syntax of the
``dell`` commands (``--set train.epochs=5``) and of the programs in ``collectors/``
(``--set workers=1 --set env.observation.bev_size=32``).

A key names a path into the mapping, its parts joined by dots; mappings on the way are created
when absent; the value is parsed as YAML (``5`` an int, ``[Merge]`` a list, ``null`` None).

Example:
    >>> from dell_rl.data.overrides import apply_overrides
    >>> apply_overrides({"workers": 2, "env": {}}, ["workers=1", "env.observation.bev_size=32"])
    {'workers': 1, 'env': {'observation': {'bev_size': 32}}}
    >>> apply_overrides({"workers": 2}, ["wokers=1"])
    Traceback (most recent call last):
    ...
    ValueError: --set 'wokers=1': write KEY=VALUE (nested keys joined by dots) with a key of workers
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import yaml

__all__ = ["apply_overrides"]


def apply_overrides(config: Mapping[str, Any], assignments: Iterable[str], *,
                    sections: Sequence[str] | None = None) -> dict:
    """A deep copy of ``config`` with every ``KEY=VALUE`` of ``assignments`` set.

    Args:
        config: the nested mapping (a loaded YAML file, ``StudyConfig.to_dict()``).
        assignments: ``"a.b.c=VALUE"`` strings, applied in order.
        sections: when given, keys are ``SECTION.KEY`` with a section of these; otherwise the
            first part of a key must be a key of ``config`` (a typo is refused, not added).

    Raises:
        ValueError: naming the assignment and what is wrong with it.
    """
    out = copy.deepcopy(dict(config))
    roots = list(out) if sections is None else list(sections)
    form, what = ("KEY=VALUE", "key") if sections is None else ("SECTION.KEY=VALUE", "section")
    for text in assignments:
        key, sep, value = str(text).partition("=")
        path = [p for p in key.strip().split(".") if p]
        if not sep or not path or path[0] not in roots or (sections is not None and len(path) < 2):
            raise ValueError(f"--set {text!r}: write {form} (nested keys joined by dots) with a {what} "
                             f"of {', '.join(roots)}")
        node = out
        for i, part in enumerate(path[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {text!r}: {'.'.join(path[:i + 1])} is not a section")
        try:
            node[path[-1]] = yaml.safe_load(value)
        except yaml.YAMLError as err:
            raise ValueError(f"--set {text!r}: the value is not valid YAML ({err})") from None
    return out
