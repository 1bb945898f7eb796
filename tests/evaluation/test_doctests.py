"""The `>>>` examples in the evaluation docstrings run (and stay true)."""

import doctest
import importlib

import pytest

MODULES = [
    "dell_rl.evaluation",
    "dell_rl.evaluation.policies",
    "dell_rl.evaluation.records",
    "dell_rl.evaluation.rollout",
    "dell_rl.evaluation.evaluate",
    "dell_rl.data.atomic",
    "dell_rl.cli",
]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
