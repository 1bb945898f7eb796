"""The packages are floors: a module of dell_rl imports only from its own floor or those below."""

import ast
from pathlib import Path

import dell_rl

#: top floor first (README "Layout"); a floor may import from any floor after it
FLOORS = ["cli", "study", "trainers", "collectors", "evaluation", "envs", "lifelong", "objectives",
          "modules", "expert", "world", "control", "dpmm", "data", "cluster"]
ROOT = Path(dell_rl.__file__).parent


def floor_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "dell_rl" and len(parts) > 1 else None


def test_every_import_goes_down():
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        own = rel.parts[0] if rel.parts[0] != "__init__" else None
        if own is None:
            continue  # dell_rl/__init__.py registers the envs
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for target in targets:
                floor = floor_of(target)
                if floor and floor != own and FLOORS.index(floor) < FLOORS.index(own):
                    upward.append(f"{rel}: {target}")
    assert not upward, "imports that go up a floor:\n" + "\n".join(upward)


def test_every_package_has_a_floor():
    packages = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    packages |= {p.stem for p in ROOT.glob("*.py") if p.stem != "__init__"}
    assert packages <= set(FLOORS), packages - set(FLOORS)
