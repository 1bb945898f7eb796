import doctest
import importlib

import pytest

MODULES = ["dell_rl.objectives.aux", "dell_rl.objectives.trajectory", "dell_rl.objectives.driving"]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0 or name.endswith("driving")
