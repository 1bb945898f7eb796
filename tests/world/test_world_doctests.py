"""The `>>>` examples in the world and controller docstrings run (and stay true)."""

import doctest
import importlib

import pytest

MODULES = [
    "dell_rl.world.path",
    "dell_rl.world.agents",
    "dell_rl.world.regulations",
    "dell_rl.world.world",
    "dell_rl.control",
]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
