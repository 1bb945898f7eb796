"""Run results: reading run directories (``results.json``) and grouping the runs by strategy.

A run directory ``runs/<name>/`` holds ``results.json`` (one strategy, one seed; written by
the protocol runner) and, for DeLL-family runs, ``fks_samples.npz`` and
``trajectory_anchors.npz``. The results schema (keys that are read; others are carried along)::

    strategy, config_name, seed, versions, abilities,
    sr_matrix [stages × abilities] (percent), stages [{after_task, index, driving_score,
    success_rate, multi_ability_success_rate, knowledge_spaces: {K_f, K_t} | null, ...}],
    metrics {FR, PFR, FT, BT (null when undefined), avg_driving_score, avg_success_rate,
    avg_multi_ability_success_rate},
    cost {data_ratio, train_wall_time_s, ...}, artifacts {fks_samples, trajectory_anchors}

:func:`group_runs` is the one grouping and order of runs that every table, note and plot of
the report (:mod:`dell_rl.study.report`, :mod:`dell_rl.study.plots`) lists them in.

Example:
    >>> from dell_rl.study.results import group_runs
    >>> runs = [{"strategy": s, "seed": seed} for s, seed in
    ...         [("joint", 0), ("dell", 1), ("finetune", 0), ("dell", 0), ("custom", 0)]]
    >>> [(g.label, g.seeds) for g in group_runs(runs, check=False)]
    [('finetune', [0]), ('dell', [0, 1]), ('custom', [0]), ('joint', [0])]
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "RESULTS_FILE",
    "STRATEGY_ORDER",
    "RunGroup",
    "collect_results",
    "find_runs",
    "group_runs",
    "load_results",
]

#: the file a run directory holds
RESULTS_FILE = "results.json"
#: the order strategies are listed in (others follow, alphabetically)
STRATEGY_ORDER = ("finetune", "er", "packnet", "ewc", "lwf", "dell", "dell-no-ffem",
                  "dell-no-tfem", "dell-no-etd", "joint")
#: keys every results.json must hold
REQUIRED_KEYS = ("strategy", "seed", "abilities", "sr_matrix", "stages", "metrics")


# --------------------------------------------------------------------------------------- loading

def load_results(path_or_dir: str | os.PathLike) -> dict:
    """Read and check one run's ``results.json``.

    Args:
        path_or_dir: the ``results.json`` file or the run directory holding it.

    Returns:
        The results dict, plus ``"run_dir"``: the directory it was read from (where its
        artifacts lie).

    Raises:
        FileNotFoundError: no such file (the message names it).
        ValueError: not JSON, or a required key is missing (the message names the file).

    Example:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> from dell_rl.study.results import load_results
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "results.json").write_text(json.dumps({"strategy": "joint", "seed": 0,
        ...     "abilities": ["Merge"], "sr_matrix": [[50.0]], "stages": [{}], "metrics": {}}))
        >>> load_results(d)["strategy"]
        'joint'
        >>> load_results(d / "nowhere")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: no results file .../nowhere/results.json ...
    """
    path = Path(path_or_dir)
    if path.is_dir() or path.suffix != ".json":
        path = path / RESULTS_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"no results file {path} (a run directory must hold {RESULTS_FILE}, written by the "
            "protocol runner at the end of a run)"
        )
    try:
        text = path.read_text()
        results = json.loads(text, parse_constant=_no_constant)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        what = "empty" if not path.stat().st_size else "truncated or not valid JSON"
        raise ValueError(f"{path} is {what} ({e}); rerun the study or delete the file") from None
    except ValueError as e:  # NaN / Infinity, which write_json_atomic never writes
        raise ValueError(f"{path}: {e}; rerun the study or delete the file") from None
    if not isinstance(results, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(results).__name__}")
    _check_results(results, str(path))
    results["run_dir"] = str(path.parent)
    return results


def find_runs(root: str | os.PathLike) -> list[Path]:
    """Every ``results.json`` below ``root`` (``root`` itself included), sorted.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from dell_rl.study.results import find_runs
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "a" / "deep").mkdir(parents=True)
        >>> _ = (root / "a" / "deep" / "results.json").write_text("{}")
        >>> [p.relative_to(root).as_posix() for p in find_runs(root)]
        ['a/deep/results.json']
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"no run folder {root}: pass the directory that holds runs/<name>/")
    return sorted(root.rglob(RESULTS_FILE))


def _no_constant(name: str):
    raise ValueError(f"it holds {name}, not a number")


def _check_results(results: Mapping, where: str) -> None:
    """Raise ValueError (naming ``where``) when ``results`` lacks the keys the report reads, or
    they have the wrong types or shapes."""
    missing = [k for k in REQUIRED_KEYS if k not in results]
    if missing:
        raise ValueError(f"{where}: results lack {missing}; expected at least {list(REQUIRED_KEYS)}")
    sr, abilities = results["sr_matrix"], results["abilities"]
    if not isinstance(abilities, list) or not all(isinstance(a, str) for a in abilities):
        raise ValueError(f"{where}: abilities must be a list of ability names, got {abilities!r}")
    if not isinstance(sr, list) or not all(isinstance(row, list) for row in sr) or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for row in sr for v in row):
        raise ValueError(f"{where}: sr_matrix must be a list of rows of numbers (success rates in %)")
    if not isinstance(results["stages"], list) or not all(isinstance(st, dict) for st in results["stages"]):
        raise ValueError(f"{where}: stages must be a list of stage summaries (JSON objects)")
    if not sr or any(len(row) != len(abilities) for row in sr):
        raise ValueError(
            f"{where}: sr_matrix must have one row per stage and one column per ability "
            f"({len(abilities)} abilities {list(abilities)})"
        )
    if len(results["stages"]) != len(sr):
        raise ValueError(
            f"{where}: {len(results['stages'])} stages but {len(sr)} sr_matrix rows; "
            "there must be one stage summary per row"
        )


def collect_results(inputs, full: bool = True) -> list[dict]:
    """Results dicts from a root folder, a run folder or file, a dict, or a list of those.

    Args:
        inputs: folders of runs (searched with :func:`find_runs`), run directories,
            ``results.json`` paths, results dicts, or a list mixing those.
        full: given dicts must hold everything the report reads (what :func:`load_results`
            checks) and at least one run must be given; otherwise a dict needs only
            ``strategy`` and ``seed`` (and what metrics it has), as for a terminal table.

    Example:
        >>> from dell_rl.study.results import collect_results
        >>> collect_results([{"strategy": "dell", "seed": 0}], full=False)
        [{'strategy': 'dell', 'seed': 0}]
        >>> collect_results([{"strategy": "dell", "seed": 0}])
        Traceback (most recent call last):
        ...
        ValueError: results of dell seed 0: results lack ['abilities', 'sr_matrix', 'stages', 'metrics']; expected at least ['strategy', 'seed', 'abilities', 'sr_matrix', 'stages', 'metrics']
    """
    if isinstance(inputs, (str, os.PathLike, Mapping)):
        inputs = [inputs]
    out = []
    for item in inputs:
        if isinstance(item, Mapping):
            if full:
                _check_results(item, f"results of {item.get('strategy', '?')} seed {item.get('seed', '?')}")
            elif "strategy" not in item or "seed" not in item:
                raise ValueError("comparison_table needs 'strategy' and 'seed' in every results dict; "
                                 f"got keys {sorted(item)}")
            out.append(dict(item))
            continue
        path = Path(item)
        if path.is_dir() and not (path / RESULTS_FILE).is_file():
            found = find_runs(path)
            if not found:
                raise FileNotFoundError(f"no {RESULTS_FILE} below {path}")
            out.extend(load_results(p) for p in found)
        else:
            out.append(load_results(path))
    if full and not out:
        raise ValueError("no runs given: pass run directories, results.json files or results dicts")
    return out


# -------------------------------------------------------------------------------------- grouping

@dataclass
class RunGroup:
    """The runs (seeds) of one strategy and config, as :func:`group_runs` makes them."""

    label: str
    strategy: str
    config: str
    runs: list[dict] = field(default_factory=list)

    @property
    def abilities(self) -> list[str]:
        return list(self.runs[0]["abilities"])

    @property
    def seeds(self) -> list:
        return [r["seed"] for r in self.runs]

    @property
    def is_joint(self) -> bool:
        """Trained on every task at once: the ``joint`` strategy, or not one SR row per ability."""
        first = self.runs[0]
        return self.strategy == "joint" or len(first.get("sr_matrix") or []) != len(first.get("abilities") or [])

    @property
    def is_dell_family(self) -> bool:
        return self.strategy.startswith("dell") or any(
            s.get("knowledge_spaces") for r in self.runs for s in r["stages"])

    def stage_label(self, i: int) -> str:
        """The row title of stage ``i``: ``After task 2 (TSign)``."""
        if self.is_joint:
            return "After all tasks (joint)"
        stage = self.runs[0]["stages"][i]
        return f"After task {i + 1} ({stage.get('after_task', self.abilities[i])})"

    def stage_values(self, *keys: str) -> np.ndarray:
        """[seeds, stages] array of ``stages[i][keys[0]][keys[1]]...`` (nan where missing).

        Example:
            >>> from dell_rl.study.results import RunGroup
            >>> g = RunGroup("dell", "dell", "default", [
            ...     {"stages": [{"knowledge_spaces": {"K_f": 3}}, {"knowledge_spaces": None}]}])
            >>> g.stage_values("knowledge_spaces", "K_f")
            array([[ 3., nan]])
        """
        def value(stage: Mapping) -> float:
            for key in keys:
                stage = (stage or {}).get(key)
            return math.nan if stage is None else float(stage)

        return np.array([[value(s) for s in r["stages"]] for r in self.runs], dtype=float)


def _seed_key(results: Mapping) -> tuple:
    """Sort key of a run's seed: numbers numerically, then anything else as text."""
    seed = results["seed"]
    numeric = isinstance(seed, (int, float)) and not isinstance(seed, bool)
    return (0, seed, "") if numeric else (1, 0, str(seed))


def _config(results: Mapping) -> str:
    return str(results.get("config_name") or "default")


def _order_key(group: RunGroup) -> tuple:
    """Joint last; by config; strategies in :data:`STRATEGY_ORDER`, others by name."""
    order = STRATEGY_ORDER.index(group.strategy) if group.strategy in STRATEGY_ORDER else len(STRATEGY_ORDER)
    return (group.is_joint, group.config, order, group.strategy)


def group_runs(results: Iterable[Mapping], check: bool = True) -> list[RunGroup]:
    """Runs grouped by strategy (and config), seeds sorted, groups in the report's order.

    A group is labelled by its strategy, with the config name when the runs come from several
    configs.

    Args:
        results: results dicts.
        check: refuse a seed given twice and seeds of one group that differ in abilities or
            stages (needs full results dicts, :func:`collect_results`).
    """
    results = list(results)
    several = len({_config(r) for r in results}) > 1
    groups: dict[str, RunGroup] = {}
    for r in results:
        label = f"{r['strategy']} ({_config(r)})" if several else str(r["strategy"])
        groups.setdefault(label, RunGroup(label, str(r["strategy"]), _config(r))).runs.append(r)
    for g in groups.values():
        g.runs.sort(key=_seed_key)
        if check:
            _check_group(g)
    return sorted(groups.values(), key=_order_key)


def _check_group(group: RunGroup) -> None:
    seen = {}
    for r in group.runs:
        where = r.get("run_dir", "(in memory)")
        if r["seed"] in seen:
            raise ValueError(
                f"{group.label} seed {r['seed']} appears twice ({seen[r['seed']]} and {where}); "
                "pass each run once"
            )
        seen[r["seed"]] = where
        if list(r["abilities"]) != group.abilities or len(r["sr_matrix"]) != len(group.runs[0]["sr_matrix"]):
            raise ValueError(
                f"{group.label} seed {r['seed']} ({where}) has abilities {r['abilities']} / "
                f"{len(r['sr_matrix'])} stages, unlike seed {group.runs[0]['seed']}: runs of one "
                "strategy must share the task order"
            )
