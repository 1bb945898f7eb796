"""The `>>>` examples in the env, scenario and expert docstrings run (and stay true)."""

import doctest
import importlib
import pkgutil

import pytest

import dell_rl.envs
import dell_rl.envs.scenarios

MODULES = sorted(
    {m.name for m in pkgutil.iter_modules(dell_rl.envs.__path__, "dell_rl.envs.")}
    | {m.name for m in pkgutil.iter_modules(dell_rl.envs.scenarios.__path__, "dell_rl.envs.scenarios.")}
    | {"dell_rl.expert.planner"}
)


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
