"""Every module of dell_rl: its ``>>>`` examples run and stay true (one test per module, found
by walking the package, so a new module's examples run without being listed anywhere)."""

import doctest
import importlib
import pkgutil
from pathlib import Path

import pytest

import dell_rl

ROOT = Path(dell_rl.__file__).parent
MODULES = sorted(m.name for m in pkgutil.walk_packages(dell_rl.__path__, "dell_rl."))


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (above)"


def test_the_walk_finds_every_module():
    """A folder without ``__init__.py`` would hide its modules from the walk."""
    on_disk = {".".join(("dell_rl", *p.relative_to(ROOT).with_suffix("").parts)).removesuffix(".__init__")
               for p in ROOT.rglob("*.py")}
    assert on_disk - {"dell_rl"} == set(MODULES)
