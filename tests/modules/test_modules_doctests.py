import doctest
import importlib

import pytest

MODULES = [
    "dell_rl.modules.config", "dell_rl.modules.outputs", "dell_rl.modules.backbone",
    "dell_rl.modules.aux_heads", "dell_rl.modules.scene_decoder", "dell_rl.modules.heads",
    "dell_rl.modules.knowledge_space", "dell_rl.modules.enhancement",
    "dell_rl.modules.trajectory_decoder", "dell_rl.modules.model", "dell_rl.modules.policy",
]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
