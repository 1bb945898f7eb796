"""The study report: the paper's Tables 1–3 and figures from a set of run directories.

A run directory ``runs/<name>/`` holds ``results.json`` (one strategy, one seed; written by
the protocol runner) and, for DeLL-family runs, ``fks_samples.npz`` and
``trajectory_anchors.npz``. :func:`write_report` groups the runs by strategy, averages over
seeds (``mean ± 95% CI``, Student t, :func:`~dell_rl.study.statistics.mean_ci`) and writes
``report.md`` with PNG plots under ``plots/``:

- Table 1 per strategy: one row per stage (DS, SR, the abilities' SR, multi-ability mean)
  and its lifelong-metrics row (FR, PFR, FT, BT, Avg DS, Avg SR, Avg Multi-Ab SR);
- Table 2: one row per strategy with the training cost (data ratio, train time relative to
  finetune) and the metrics; ``joint`` is the upper-bound row;
- Table 3: the DeLL ablations;
- plots: SR-matrix heatmaps, per-stage DS / SR / multi-ability SR (paper Fig. 1), knowledge
  space sizes K_f / K_t, a t-SNE of the fused knowledge space samples, the trajectory anchors.

The results schema (keys that are read; others are carried along)::

    strategy, config_name, seed, versions, abilities,
    sr_matrix [stages × abilities] (percent), stages [{after_task, index, driving_score,
    success_rate, multi_ability_success_rate, knowledge_spaces: {K_f, K_t} | null, ...}],
    metrics {FR, PFR, FT, BT (null when undefined), avg_driving_score, avg_success_rate,
    avg_multi_ability_success_rate},
    cost {data_ratio, train_wall_time_s, ...}, artifacts {fks_samples, trajectory_anchors}

**What the tables print.** FT, BT and the averages as computed. FR and PFR as the paper's
formula gives them, except where an SR they divide by rests on fewer than
:data:`~dell_rl.lifelong.metrics.MIN_DENOMINATOR_SUCCESSES` successful evaluation routes: then
the cell is "—" and the notes under the table give the paper value and the reason
(:func:`shown_metric`, :func:`comparison_notes`; ``results.json`` keeps the paper value).

Example:
    >>> from dell_rl.study.report import comparison_table
    >>> runs = [{"strategy": "dell", "seed": s, "metrics": {"FR": fr, "PFR": 30.0, "FT": 42.0,
    ...          "BT": 61.0, "avg_driving_score": 74.0, "avg_success_rate": 50.0,
    ...          "avg_multi_ability_success_rate": 52.0}} for s, fr in [(0, 33.0), (1, 35.0)]]
    >>> print(comparison_table(runs))  # doctest: +NORMALIZE_WHITESPACE
    strategy  seeds  FR            PFR    FT     BT     Avg DS  Avg SR  Avg MA-SR
    dell      2      34.00 ± 12.71 30.00 ± 0.00 42.00 ± 0.00 61.00 ± 0.00 74.00 ± 0.00 50.00 ± 0.00 52.00 ± 0.00
"""

from __future__ import annotations

import io
import json
import math
import os
import platform
import re
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dell_rl.data.atomic import atomic_write
from dell_rl.data.npz_io import read_npz
from dell_rl.data.storage import StorageError
from dell_rl.lifelong.metrics import MIN_DENOMINATOR_SUCCESSES, lifelong_metrics, ratio_support
from dell_rl.study.statistics import format_mean_ci, mean_ci

__all__ = [
    "RESULTS_FILE",
    "STRATEGY_ORDER",
    "ABLATION_ORDER",
    "load_results",
    "find_runs",
    "write_report",
    "comparison_table",
    "comparison_notes",
    "machine_description",
    "shown_metric",
]

#: the file a run directory holds
RESULTS_FILE = "results.json"
#: the order strategies are listed in (others follow, alphabetically)
STRATEGY_ORDER = ("finetune", "er", "packnet", "ewc", "lwf", "dell", "dell-no-ffem",
                  "dell-no-tfem", "dell-no-etd", "joint")
#: Table 3's rows (those present), after the finetune baseline when it is present
ABLATION_ORDER = ("dell", "dell-no-ffem", "dell-no-tfem", "dell-no-etd")
#: keys every results.json must hold
REQUIRED_KEYS = ("strategy", "seed", "abilities", "sr_matrix", "stages", "metrics")
#: (metrics key, column title) of the lifelong and overall metrics
METRIC_COLUMNS = (("FR", "FR ↓"), ("PFR", "PFR ↓"), ("FT", "FT ↑"), ("BT", "BT ↑"),
                  ("avg_driving_score", "Avg DS ↑"), ("avg_success_rate", "Avg SR ↑"),
                  ("avg_multi_ability_success_rate", "Avg Multi-Ab SR ↑"))
#: (stage key, plot title) of the per-stage panels
STAGE_PANELS = (("driving_score", "Driving score (%)"), ("success_rate", "Success rate (%)"),
                ("multi_ability_success_rate", "Multi-ability SR (%)"))

BT_NOTE = ("the paper's printed BT (52.83 TF++, 79.63 DeLL) does not follow from its own "
           "Table 1 rows: its BT formula applied to those rows gives 54.24 and 61.99 (FR, PFR "
           "and FT do match to 0.01); BT here is the formula as written")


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
        >>> from dell_rl.study.report import load_results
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
        >>> from dell_rl.study.report import find_runs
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


def _collect(inputs) -> list[dict]:
    """Results dicts from a root folder, a run folder or file, a dict, or a list of those."""
    if isinstance(inputs, (str, os.PathLike, Mapping)):
        inputs = [inputs]
    out = []
    for item in inputs:
        if isinstance(item, Mapping):
            _check_results(item, f"results of {item.get('strategy', '?')} seed {item.get('seed', '?')}")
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
    if not out:
        raise ValueError("no runs given: pass run directories, results.json files or results dicts")
    return out


def machine_description() -> str:
    """A one-line description of this machine for the report."""
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} CPU cores, {gpu}".replace("  ", " ")


# ------------------------------------------------------------------------- what a cell prints

#: the lifelong metrics whose printed value :func:`shown_metric` may withhold
RATIO_METRICS = ("FR", "PFR")


def _routes_per_ability(results: Mapping) -> int | None:
    """Evaluation routes per ability behind each SR of a run (from its stages, else its config)."""
    abilities = results.get("abilities") or []
    counts = [s.get("num_routes") for s in results.get("stages") or [] if isinstance(s, Mapping)]
    if abilities and counts and all(isinstance(c, int) and c > 0 for c in counts):
        return min(counts) // len(abilities) or None
    ev = ((results.get("config") or {}).get("eval") or {}).get("routes_per_ability")
    return int(ev) if isinstance(ev, int) and ev > 0 else None


def _ratio_metrics(results: Mapping) -> dict:
    """The run's metrics, with ``FR_min_denominator`` / ``PFR_min_denominator`` recomputed from
    its SR matrix when its results.json predates them."""
    metrics = dict(results.get("metrics") or {})
    if any(f"{k}_min_denominator" not in metrics for k in RATIO_METRICS):
        try:
            again = lifelong_metrics(results.get("sr_matrix"))
        except (ValueError, TypeError):  # a joint run, or no matrix
            return metrics
        for k in RATIO_METRICS:
            metrics.setdefault(f"{k}_min_denominator", again[f"{k}_min_denominator"])
    return metrics


def shown_metric(results: Mapping, key: str) -> float | None:
    """The value the tables print for ``metrics[key]`` of one run (``None`` prints "—").

    FR / PFR are withheld where an SR they divide by rests on fewer than
    :data:`~dell_rl.lifelong.metrics.MIN_DENOMINATOR_SUCCESSES` successful routes
    (:func:`~dell_rl.lifelong.metrics.ratio_support`); every other metric is printed as it is.

    Example:
        >>> from dell_rl.study.report import shown_metric
        >>> run = {"abilities": ["Merge", "TSign"], "sr_matrix": [[20.0, 0.0], [60.0, 40.0]],
        ...        "stages": [{"num_routes": 10}, {"num_routes": 10}],  # 5 routes per ability
        ...        "metrics": {"FR": -200.0, "FT": 0.0}}
        >>> shown_metric(run, "FR") is None, shown_metric(run, "FT")
        (True, 0.0)
    """
    metrics = _ratio_metrics(results)
    value = metrics.get(key)
    if key in RATIO_METRICS and value is not None:
        printable, _ = ratio_support(metrics, key, _routes_per_ability(results))
        if not printable:
            return None
    return value


def _num_text(v: float) -> str:
    return f"{v:.2f}".replace("-", "−")


def notes(results: Sequence[Mapping], limit: int | None = None) -> list[str]:
    """The sentences printed under a comparison table: what FR / PFR / FT / BT mean, why a cell
    is "—" or outside [0, 100], and the routes and seeds behind each number.

    Args:
        results: results dicts.
        limit: list at most this many runs whose FR / PFR were withheld (``None``: all).
    """
    label = _labeller(results)
    ordered = sorted(results, key=lambda r: (_rank(str(r["strategy"]), _config(r), r["strategy"] == "joint"),
                                             _seed_key(r)))
    out = [
        "FR / PFR (lower is better): the share (%) of a task's success rate (SR) lost by the end "
        "of the run, against its SR right after it was learned (FR) or its best SR before (PFR), "
        "averaged over tasks; negative when a task got better later (below −100 when its SR more "
        "than doubled). FT / BT (higher is better): the mean SR (%) on tasks not learned yet / "
        "already learned, so always in [0, 100]."
    ]
    withheld, undefined, joint = [], [], []
    for r in ordered:
        metrics = _ratio_metrics(r)
        who = f"{label(r)} seed {r.get('seed')}"
        if r.get("strategy") == "joint" or all(metrics.get(k) is None for k in ("FR", "PFR", "FT", "BT")):
            joint.append(label(r))
            continue
        missing = [k for k in RATIO_METRICS if metrics.get(k) is None]
        if missing:
            undefined.append(f"{who} {' / '.join(missing)}")
        routes, parts = _routes_per_ability(r), []
        for k in RATIO_METRICS:
            printable, successes = ratio_support(metrics, k, routes)
            if metrics.get(k) is not None and not printable:
                parts.append(f"{k} {_num_text(metrics[k])} ({successes:g} of {routes} routes)")
        if parts:
            withheld.append(f"{who} " + ", ".join(parts))
    if withheld:
        more = len(withheld) - limit if limit is not None and len(withheld) > limit else 0
        listed = withheld[:len(withheld) - more] + ([f"{more} more run(s) in report.md"] if more else [])
        out.append(
            "FR / PFR are — where an SR they divide by rests on fewer than "
            f"{MIN_DENOMINATOR_SUCCESSES} successful routes: a ratio over so few is noise (over 1 "
            "success, one route more or less at the end moves it by 100 points). The paper's formula, kept in "
            "results.json, gives (the smallest denominator in brackets): " + "; ".join(listed) + ".")
    if undefined:
        out.append("FR / PFR are also — where no task was solved right after it was learned (for "
                   "PFR: ever before): every ratio would divide by 0, nothing was there to forget ("
                   + "; ".join(undefined) + ").")
    if joint:
        out.append(f"{', '.join(dict.fromkeys(joint))}: trained on every task at once, one SR row, "
                   "so no FR / PFR / FT / BT (—).")
    groups: dict[str, list[Mapping]] = {}
    for r in ordered:
        groups.setdefault(label(r), []).append(r)
    where = {}
    for name, runs in groups.items():
        routes = sorted({_routes_per_ability(r) for r in runs} - {None})
        seeds = sorted({((r.get("config") or {}).get("eval") or {}).get("seed") for r in runs} - {None})
        stages = len(runs[0].get("sr_matrix") or []) or "?"
        where[name] = (f"{'/'.join(str(n) for n in routes)} evaluation route(s) per ability"
                       + (f" (evaluation seed {'/'.join(str(s) for s in seeds)})" if seeds else "")
                       + f" after each of {stages} stage(s)") if routes else "an unknown number of routes"
    seeds = ", ".join(f"{name} {len(runs)}" for name, runs in groups.items())
    if len(set(where.values())) == 1:
        behind = f"each SR is over {next(iter(where.values()))}; seeds: {seeds}"
    else:
        behind = "; ".join(f"{name}: {len(groups[name])} seed(s), SR over {w}" for name, w in where.items())
    out.append(f"Behind each number: {behind}. With several seeds a cell is the mean ± the 95% "
               "Student-t half-width; with one, that seed's value.")
    return out


def comparison_notes(results_list, width: int = 100, limit: int | None = 6) -> str:
    """:func:`notes` of some runs, wrapped for a terminal (one paragraph a note).

    Args:
        results_list: what :func:`comparison_table` takes.
        width: line width.
        limit: list at most this many runs whose FR / PFR were withheld.
    """
    results = _results_list(results_list)
    return "\n".join(textwrap.fill(n, width=width, break_on_hyphens=False) for n in notes(results, limit))


# -------------------------------------------------------------------------------------- grouping

@dataclass
class _Group:
    """The runs (seeds) of one strategy and config."""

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
        return self.strategy == "joint" or len(self.runs[0]["sr_matrix"]) != len(self.abilities)

    @property
    def is_dell_family(self) -> bool:
        return self.strategy.startswith("dell") or any(
            s.get("knowledge_spaces") for r in self.runs for s in r["stages"])

    def metric(self, key: str) -> list:
        """``metrics[key]`` of every seed as the tables print it (``None`` where missing or
        withheld, :func:`shown_metric`)."""
        return [shown_metric(r, key) for r in self.runs]

    def stage_values(self, key: str) -> np.ndarray:
        """[seeds, stages] array of ``stages[i][key]`` (nan where missing)."""
        return np.array([[_num(s.get(key)) for s in r["stages"]] for r in self.runs], dtype=float)


def _seed_key(results: Mapping) -> tuple:
    """Sort key of a run's seed: numbers numerically, then anything else as text."""
    seed = results["seed"]
    numeric = isinstance(seed, (int, float)) and not isinstance(seed, bool)
    return (0, seed, "") if numeric else (1, 0, str(seed))


def _num(value) -> float:
    """``value`` as a float, nan for None."""
    return math.nan if value is None else float(value)


def _config(results: Mapping) -> str:
    return str(results.get("config_name") or "default")


def _labeller(results: Sequence[Mapping]):
    """``results → label``: the strategy, with its config name when several configs are present."""
    several = len({_config(r) for r in results}) > 1

    def label(r: Mapping) -> str:
        return f"{r['strategy']} ({_config(r)})" if several else str(r["strategy"])

    return label


def _rank(strategy: str, config: str, is_joint: bool) -> tuple:
    """Sort key: joint last; by config; strategies in :data:`STRATEGY_ORDER`, others by name."""
    rank = STRATEGY_ORDER.index(strategy) if strategy in STRATEGY_ORDER else len(STRATEGY_ORDER)
    return (is_joint, config, rank, strategy)


def _order_key(group: _Group) -> tuple:
    return _rank(group.strategy, group.config, group.is_joint)


def _group(results: Sequence[dict]) -> list[_Group]:
    """Runs grouped by strategy (and config), seeds sorted, checked for consistency."""
    label = _labeller(results)
    groups: dict[str, _Group] = {}
    for r in results:
        groups.setdefault(label(r), _Group(label(r), str(r["strategy"]), _config(r))).runs.append(r)
    for g in groups.values():
        g.runs.sort(key=_seed_key)
        seen = {}
        for r in g.runs:
            where = r.get("run_dir", "(in memory)")
            if r["seed"] in seen:
                raise ValueError(
                    f"{g.label} seed {r['seed']} appears twice ({seen[r['seed']]} and {where}); "
                    "pass each run once"
                )
            seen[r["seed"]] = where
            if list(r["abilities"]) != g.abilities or len(r["sr_matrix"]) != len(g.runs[0]["sr_matrix"]):
                raise ValueError(
                    f"{g.label} seed {r['seed']} ({where}) has abilities {r['abilities']} / "
                    f"{len(r['sr_matrix'])} stages, unlike seed {g.runs[0]['seed']}: runs of one "
                    "strategy must share the task order"
                )
    return sorted(groups.values(), key=_order_key)


# ---------------------------------------------------------------------------------------- tables

def md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _stage_label(group: _Group, i: int) -> str:
    if group.is_joint:
        return "After all tasks (joint)"
    stage = group.runs[0]["stages"][i]
    return f"After task {i + 1} ({stage.get('after_task', group.abilities[i])})"


def _cells(values: Iterable[float | None]) -> str:
    return format_mean_ci([None if v is None or (isinstance(v, float) and math.isnan(v)) else v
                           for v in values])


def _table1(group: _Group) -> str:
    """Table 1 of one strategy: per-stage rows, then its lifelong-metrics row."""
    abilities = group.abilities
    sr = np.array([r["sr_matrix"] for r in group.runs], dtype=float)  # [seeds, stages, abilities]
    ds, srate = group.stage_values("driving_score"), group.stage_values("success_rate")
    ma = group.stage_values("multi_ability_success_rate")
    rows = []
    for i in range(sr.shape[1]):
        rows.append([_stage_label(group, i), _cells(ds[:, i]), _cells(srate[:, i]),
                     *(_cells(sr[:, i, j]) for j in range(len(abilities))), _cells(ma[:, i])])
    stages = md_table(["After task", "DS", "SR", *abilities, "Multi-Ab Mean"], rows)
    metrics = md_table([title for _, title in METRIC_COLUMNS],
                        [[_cells(group.metric(key)) for key, _ in METRIC_COLUMNS]])
    return f"{stages}\n\nLifelong metrics:\n\n{metrics}"


def _probe_table(group: _Group) -> str | None:
    """Forgetting probes of one strategy (mean over seeds): per stage and earlier ability, the
    executed plan's displacement (m), the target speed's change (m/s) and the share of frames
    that now select another anchor / mode, since that ability's own task; then the trainable
    parameters of each stage. None when the runs recorded no probes."""
    stages = group.runs[0]["stages"]
    if group.is_joint or not all(s.get("probes") for r in group.runs for s in r["stages"]):
        return None
    abilities = group.abilities
    rows = []
    for i in range(len(stages)):
        cells = []
        for j, ability in enumerate(abilities):
            if j >= i:
                cells.append("")
                continue
            got = [r["stages"][i]["probes"][ability] for r in group.runs]
            mean = {k: float(np.mean([g[k] for g in got])) for k in got[0]}
            cells.append(f"{mean['plan_change_m']:.2f} m, {mean['speed_change_ms']:.2f} m/s, "
                         f"{100 * mean['choice_changed']:.0f} %")
        anchors = [r["stages"][i]["probes"].get("trajectory_anchors") for r in group.runs]
        drift = (f"{np.mean([a['mean_drift_m'] for a in anchors]):.2f} / "
                 f"{np.mean([a['max_drift_m'] for a in anchors]):.2f} m" if all(anchors) else "—")
        trainable = [(r["stages"][i].get("train") or {}).get("trainable_params") or {} for r in group.runs]
        main = trainable[0].get("main") or next(iter(trainable[0].values()), {})
        params = f"{main.get('total', 0):,}" if main else "—"
        rows.append([_stage_label(group, i), *cells, drift, params])
    return md_table(["After task", *abilities, "TKS anchor drift mean / max", "Trainable params"], rows)


def _time_ratios(group: _Group, finetune: _Group | None) -> list[float | None]:
    """Train wall time / finetune's (same seed when it ran, else finetune's mean), per seed."""
    if finetune is None:
        return []
    base = {r["seed"]: (r.get("cost") or {}).get("train_wall_time_s") for r in finetune.runs}
    present = [v for v in base.values() if v]
    mean_base = float(np.mean(present)) if present else None
    out = []
    for r in group.runs:
        t = (r.get("cost") or {}).get("train_wall_time_s")
        b = base.get(r["seed"]) or mean_base
        out.append(None if t is None or not b else t / b)
    return out


def _table2(groups: Sequence[_Group]) -> str:
    """Table 2: one row per strategy with cost, lifelong metrics and overall metrics."""
    finetune = {g.config: g for g in groups if g.strategy == "finetune"}
    rows = []
    for g in groups:
        cost = [r.get("cost") or {} for r in g.runs]
        name = f"{g.label} (upper bound)" if g.is_joint else g.label
        rows.append([
            name,
            format_mean_ci([c.get("data_ratio") for c in cost], prefix="×"),
            format_mean_ci(_time_ratios(g, finetune.get(g.config)), prefix="×"),
            format_mean_ci([c.get("train_wall_time_s") for c in cost], digits=1),
            *(_cells(g.metric(k)) for k in ("FR", "PFR", "FT", "BT")),
            *(_cells(g.metric(k)) for k in ("avg_driving_score", "avg_success_rate",
                                            "avg_multi_ability_success_rate")),
            str(len(g.runs)),
        ])
    return md_table(["Method", "Data", "Time", "Train time (s)", "FR ↓", "PFR ↓", "FT ↑", "BT ↑",
                      "DS ↑", "SR ↑", "Multi-Ability ↑", "Seeds"], rows)


def _ablation_table(groups: Sequence[_Group]) -> str | None:
    """Table 3 (DeLL ablations present, after the finetune baseline), or None without ablations."""
    if not any(g.strategy in ABLATION_ORDER[1:] for g in groups):
        return None
    keys = ("avg_driving_score", "avg_success_rate", "avg_multi_ability_success_rate", "FR",
            "PFR", "BT", "FT")
    rows = [[g.label, *(_cells(g.metric(k)) for k in keys), str(len(g.runs))]
            for g in groups if g.strategy in ("finetune", *ABLATION_ORDER) and not g.is_joint]
    return md_table(["Method", "Avg DS ↑", "Avg SR ↑", "Avg Multi-Ab SR ↑", "FR ↓", "PFR ↓",
                      "BT ↑", "FT ↑", "Seeds"], rows)


def _results_list(results_list) -> list[Mapping]:
    """Results dicts from dicts, run directories, results.json paths or folders of runs."""
    if isinstance(results_list, (str, os.PathLike, Mapping)):
        results_list = [results_list]
    results: list[Mapping] = []
    for item in results_list:
        results.extend([item] if isinstance(item, Mapping) else _collect(item))
    for r in results:
        if "strategy" not in r or "seed" not in r:
            raise ValueError("comparison_table needs 'strategy' and 'seed' in every results dict; "
                             f"got keys {sorted(r)}")
    return results


def comparison_table(results_list) -> str:
    """A compact plain-text comparison (one line per strategy) for printing in a terminal;
    :func:`comparison_notes` gives the lines that go under it.

    Args:
        results_list: results dicts (each needs ``strategy``, ``seed`` and ``metrics``), run
            directories, ``results.json`` paths, or a folder of runs.

    Returns:
        Aligned columns: strategy, seeds, FR, PFR, FT, BT, Avg DS, Avg SR, Avg MA-SR, each
        ``mean ± 95% CI`` over seeds (``—`` where undefined or withheld, :func:`shown_metric`).
    """
    results = _results_list(results_list)
    label = _labeller(results)
    groups: dict[str, list[Mapping]] = {}
    for r in results:
        groups.setdefault(label(r), []).append(r)
    strategies = sorted(groups, key=lambda lbl: _rank(str(groups[lbl][0]["strategy"]),
                                                      _config(groups[lbl][0]),
                                                      groups[lbl][0]["strategy"] == "joint"))
    header = ["strategy", "seeds", "FR", "PFR", "FT", "BT", "Avg DS", "Avg SR", "Avg MA-SR"]
    keys = [k for k, _ in METRIC_COLUMNS]
    table = [header] + [
        [s, str(len(groups[s])),
         *(_cells([shown_metric(r, k) for r in groups[s]]) for k in keys)]
        for s in strategies
    ]
    widths = [max(len(row[c]) for row in table) for c in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip()
                     for row in table)


# ----------------------------------------------------------------------------------------- plots

def _save(fig, path: Path) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file in the folder, then rename)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write(path, lambda f: f.write(buf.getvalue()))
    return path


def _figure(width: float, height: float):
    """A matplotlib Figure on the Agg canvas (no pyplot, no global backend change)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_") or "run"


def _plot_sr_matrix(group: _Group, plots: Path) -> Path:
    sr = np.array([r["sr_matrix"] for r in group.runs], dtype=float).mean(axis=0)
    fig = _figure(1.3 * sr.shape[1] + 2.5, 0.7 * sr.shape[0] + 1.8)
    ax = fig.add_subplot()
    im = ax.imshow(sr, vmin=0.0, vmax=100.0, cmap="viridis", aspect="auto")
    for (i, j), v in np.ndenumerate(sr):
        ax.text(j, i, f"{v:.1f}", ha="center", va="center", color="white" if v < 60 else "black",
                fontsize=9)
    ax.set_xticks(range(sr.shape[1]), group.abilities)
    ax.set_yticks(range(sr.shape[0]), [_stage_label(group, i).replace("After ", "")
                                       for i in range(sr.shape[0])])
    ax.set_xlabel("evaluated ability")
    ax.set_ylabel("after training on")
    ax.set_title(f"SR (%) {group.label}, mean over {len(group.runs)} seed(s)")
    fig.colorbar(im, ax=ax, label="SR (%)")
    return _save(fig, plots / f"sr_matrix_{_slug(group.label)}.png")


def _plot_per_stage(groups: Sequence[_Group], plots: Path) -> Path | None:
    lifelong = [g for g in groups if not g.is_joint]
    if not lifelong:
        return None
    fig = _figure(15, 4.2)
    axes = fig.subplots(1, len(STAGE_PANELS))
    ref = lifelong[0]
    x = np.arange(1, len(ref.abilities) + 1)
    for ax, (key, title) in zip(axes, STAGE_PANELS, strict=True):
        for g in groups:
            v = g.stage_values(key)
            if g.is_joint:
                ax.axhline(np.nanmean(v), ls="--", color="grey", label=f"{g.label} (upper bound)")
                continue
            mean, gx = np.nanmean(v, axis=0), np.arange(1, v.shape[1] + 1)
            line, = ax.plot(gx, mean, marker="o", label=g.label)
            if v.shape[0] > 1:
                half = np.array([mean_ci(v[:, i])[1] for i in range(v.shape[1])])
                ax.fill_between(gx, mean - half, mean + half, color=line.get_color(), alpha=0.15)
        ax.set_xticks(x, [f"{i}\n{a}" for i, a in zip(x, ref.abilities, strict=True)])
        ax.set_xlabel("after task")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, plots / "per_stage.png")


def _plot_knowledge_spaces(groups: Sequence[_Group], plots: Path) -> Path | None:
    ks = [g for g in groups if any(s.get("knowledge_spaces") for r in g.runs for s in r["stages"])]
    if not ks:
        return None
    fig = _figure(10, 4)
    axes = fig.subplots(1, 2)
    for ax, key in zip(axes, ("K_f", "K_t"), strict=True):
        for g in ks:
            v = np.array([[_num((s.get("knowledge_spaces") or {}).get(key)) for s in r["stages"]]
                          for r in g.runs], dtype=float)
            x = np.arange(1, v.shape[1] + 1)
            ax.plot(x, np.nanmean(v, axis=0), marker="o", label=g.label)
            ax.set_xticks(x, [f"{i + 1}\n{s.get('after_task', '')}"
                              for i, s in enumerate(g.runs[0]["stages"])])
        ax.set_title(f"{key} (knowledge-space size) per stage")
        ax.set_xlabel("after task")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, plots / "knowledge_spaces.png")


def _artifact(group: _Group, key: str) -> tuple[dict | None, Path | None, str]:
    """The first seed of ``group`` whose artifact ``key`` exists: (run, path, why-not note)."""
    reasons = []
    for r in group.runs:
        name = (r.get("artifacts") or {}).get(key)
        if not name:
            continue
        if "run_dir" not in r:
            reasons.append(f"seed {r['seed']}: results given in memory, {name} cannot be located")
            continue
        path = Path(r["run_dir"]) / name
        if path.is_file():
            return r, path, ""
        reasons.append(f"seed {r['seed']}: {path} missing")
    return None, None, "; ".join(reasons) or f"no run recorded a {key} artifact"


def _plot_tsne(group: _Group, plots: Path, max_points: int, perplexity: float,
               max_iter: int) -> tuple[Path | None, str]:
    run, path, why = _artifact(group, "fks_samples")
    if path is None:
        return None, why
    try:
        z = read_npz(path)  # numeric arrays only: a pickled one is refused, not run
    except StorageError as err:
        return None, str(err)
    if "features" not in z or "ability" not in z:
        return None, f"{path} lacks 'features' / 'ability' arrays"
    try:
        features, ability = np.asarray(z["features"], dtype=np.float32), np.asarray(z["ability"], dtype=np.int64)
    except (TypeError, ValueError) as err:
        return None, f"{path} holds non-numeric 'features' / 'ability' ({err})"
    if not np.isfinite(features).all():
        return None, f"{path} holds NaN or inf features"
    features = features.reshape(len(features), -1)
    if len(features) != len(ability):
        return None, f"{path}: {len(features)} features but {len(ability)} ability labels"
    if len(features) < 5:
        return None, f"{path}: only {len(features)} samples, too few for t-SNE"
    rng = np.random.default_rng(0)
    if len(features) > max_points:
        keep = np.sort(rng.choice(len(features), size=max_points, replace=False))
        features, ability = features[keep], ability[keep]
    from sklearn.manifold import TSNE

    p = float(min(perplexity, (len(features) - 1) / 3.0))
    xy = TSNE(n_components=2, perplexity=p, init="pca", learning_rate="auto", max_iter=max_iter,
              random_state=0).fit_transform(features)
    fig = _figure(6.5, 5.5)
    ax = fig.add_subplot()
    names = group.abilities
    for a in np.unique(ability):
        m = ability == a
        name = names[int(a)] if 0 <= int(a) < len(names) else "other"
        ax.scatter(xy[m, 0], xy[m, 1], s=6, alpha=0.7, label=name)
    ax.legend(fontsize=8, markerscale=2)
    ax.set_title(f"t-SNE of FKS samples: {group.label} seed {run['seed']} ({len(xy)} points)")
    ax.set_xticks([])
    ax.set_yticks([])
    return _save(fig, plots / f"fks_tsne_{_slug(group.label)}.png"), ""


def _plot_anchors(group: _Group, plots: Path) -> tuple[Path | None, str]:
    run, path, why = _artifact(group, "trajectory_anchors")
    if path is None:
        return None, why
    try:
        z = read_npz(path)
    except StorageError as err:
        return None, str(err)
    stages = sorted((int(k.split("_", 1)[1]), k) for k in z if re.fullmatch(r"stage_\d+", k))
    if not stages:
        return None, f"{path} holds no stage_<i> arrays"
    last, key = stages[-1]
    try:
        anchors = np.asarray(z[key], dtype=float)
    except (TypeError, ValueError) as err:
        return None, f"{path}: '{key}' is not numeric ({err})"
    if anchors.ndim != 3 or anchors.shape[-1] != 2:
        return None, f"{path}: {key} has shape {anchors.shape}, expected [K, T, 2]"
    if not np.isfinite(anchors).all():
        return None, f"{path}: {key} holds NaN or inf"
    fig = _figure(5, 6)
    ax = fig.add_subplot()
    for a in anchors:  # ego frame: x forward (up the page), y left (to the left)
        ax.plot(np.r_[0.0, a[:, 1]], np.r_[0.0, a[:, 0]], lw=1, alpha=0.8)
    ax.plot([0], [0], marker="^", color="black", ms=10, label="ego")
    ax.invert_xaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("y (m, left ←)")
    ax.set_ylabel("x (m, forward)")
    ability = group.abilities[last] if 0 <= last < len(group.abilities) else "?"
    ax.set_title(f"{group.label} seed {run['seed']}: {len(anchors)} anchors after stage "
                 f"{last + 1} ({ability})", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, plots / f"anchors_{_slug(group.label)}.png"), ""


# ---------------------------------------------------------------------------------------- report

def _where(results: Mapping, out_dir: Path) -> str:
    """The run directory of ``results`` relative to the report (``(in memory)`` without one)."""
    if "run_dir" not in results:
        return "(in memory)"
    try:
        return Path(os.path.relpath(results["run_dir"], out_dir)).as_posix()
    except ValueError:  # another drive
        return str(results["run_dir"])


def _reading(groups: Sequence[_Group], machine: str | None, out_dir: Path) -> str:
    runs = sum(len(g.runs) for g in groups)
    text = [
        "## Reading this report", "",
        "Success rates (SR) are in percent over fixed, seeded evaluation routes; the driving "
        "score (DS) is route completion × infraction penalties. `SR[i][j]` is the success rate "
        "on task j after training on task i. FR and PFR measure forgetting (lower is better), "
        "FT and BT transfer (higher is better); ratios with a zero denominator are left out and a "
        "metric with none left is —; FR and PFR are also — where an SR they divide by rests on "
        f"fewer than {MIN_DENOMINATOR_SUCCESSES} successful routes (the notes under the first "
        "table give the paper value). Every number is the mean over seeds, with ± the 95% "
        "Student-t confidence half-width when there is more than one seed. "
        f"Note: {BT_NOTE}.", "",
        f"Runs: {runs} in {len(groups)} group(s) (run directories relative to this report):", "",
    ]
    for g in groups:
        dirs = ", ".join(f"seed {r['seed']}: `{_where(r, out_dir)}`" for r in g.runs)
        versions = sorted({str((r.get("versions") or {}).get("dell-rl", "?")) for r in g.runs})
        text.append(f"- **{g.label}** ({len(g.runs)} seed(s); dell-rl {', '.join(versions)}): {dirs}")
    if machine:
        text += ["", f"Machine: {machine}."]
    return "\n".join(text)


def write_report(run_dirs_or_results, out_dir: str | os.PathLike, title: str = "DeLL lifelong study",
                 machine: str | None = None, tsne_max_points: int = 2000,
                 tsne_perplexity: float = 30.0, tsne_max_iter: int = 1000) -> Path:
    """Write ``out_dir/report.md`` and its plots under ``out_dir/plots/``.

    Args:
        run_dirs_or_results: a folder of runs (searched with :func:`find_runs`), run
            directories, ``results.json`` paths, results dicts, or a list mixing those.
        out_dir: where ``report.md`` and ``plots/`` go (created).
        title: the report's heading.
        machine: where the runs ran, e.g. ``f"{platform.processor()}, {os.cpu_count()} CPUs"``.
        tsne_max_points: the FKS samples are subsampled to at most this many for t-SNE.
        tsne_perplexity: t-SNE perplexity (lowered to ``(n-1)/3`` for small samples).
        tsne_max_iter: t-SNE optimisation steps (at least 250).

    Returns:
        The path of ``report.md``.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from dell_rl.study.report import write_report
        >>> def run(strategy, seed, sr):
        ...     stages = [{"after_task": a, "index": i, "driving_score": 70.0, "success_rate": 50.0,
        ...                "multi_ability_success_rate": 50.0} for i, a in enumerate(["Merge", "TSign"])]
        ...     return {"strategy": strategy, "seed": seed, "abilities": ["Merge", "TSign"],
        ...             "sr_matrix": sr, "stages": stages, "metrics": {"FR": 50.0}}
        >>> runs = [run("finetune", 0, [[80.0, 20.0], [40.0, 60.0]]),
        ...         run("finetune", 1, [[60.0, 20.0], [40.0, 60.0]])]
        >>> out = write_report(runs, tempfile.mkdtemp())
        >>> text = out.read_text()
        >>> "| After task 1 (Merge) | 70.00 ± 0.00 | 50.00 ± 0.00 | 70.00 ± 127.06 |" in text
        True
        >>> sorted(p.name for p in (out.parent / "plots").iterdir())
        ['per_stage.png', 'sr_matrix_finetune.png']
    """
    if tsne_max_points < 5:
        raise ValueError(f"tsne_max_points must be at least 5, got {tsne_max_points}")
    if tsne_max_iter < 250:
        raise ValueError(f"tsne_max_iter must be at least 250 (sklearn's minimum), got {tsne_max_iter}")
    groups = _group(_collect(run_dirs_or_results))
    out_dir = Path(out_dir)
    plots = out_dir / "plots"
    plots.mkdir(parents=True, exist_ok=True)

    def link(path: Path, alt: str) -> str:
        return f"![{alt}]({path.relative_to(out_dir).as_posix()})"

    md = [f"# {title}", "", _reading(groups, machine, out_dir), "",
          "## Strategies compared (Table 2 layout)", "", "Data: frames trained on / frames finetune sees; Time: train wall time / finetune's "
          "(same seed).", "", _table2(groups), "",
          "\n".join(f"- {n}" for n in notes([r for g in groups for r in g.runs])), ""]
    ablation = _ablation_table(groups)
    md += ["## Ablations (Table 3 layout)", ""]
    md += [ablation if ablation else "No ablation runs (dell-no-ffem / dell-no-tfem / dell-no-etd).", ""]

    md += ["## Per-strategy results (Table 1 layout)", ""]
    for g in groups:
        md += [f"### {g.label} ({len(g.runs)} seed(s): {', '.join(str(s) for s in g.seeds)})", "",
               _table1(g), "", link(_plot_sr_matrix(g, plots), f"SR matrix {g.label}"), ""]
        probes = _probe_table(g)
        if probes:
            md += ["Forgetting probes (open loop, fixed expert frames per ability; per earlier ability: "
                   "plan displacement, target-speed change, frames selecting another anchor or mode, "
                   "since its own task; mean over seeds):", "", probes, ""]

    md += ["## Figures", "", "### DS, SR and multi-ability SR per stage", ""]
    per_stage = _plot_per_stage(groups, plots)
    md += [link(per_stage, "per-stage metrics") if per_stage else
           "Skipped: no lifelong (non-joint) runs.", ""]
    md += ["### Knowledge-space sizes K_f, K_t per stage", ""]
    ks = _plot_knowledge_spaces(groups, plots)
    md += [link(ks, "knowledge spaces") if ks else
           "Skipped: no run recorded knowledge_spaces (only DeLL-family models have them).", ""]

    dell = [g for g in groups if g.is_dell_family]
    md += ["### t-SNE of the fused knowledge-space samples", ""]
    md += [] if dell else ["Skipped: no DeLL-family runs.", ""]
    for g in dell:
        path, why = _plot_tsne(g, plots, tsne_max_points, tsne_perplexity, tsne_max_iter)
        md += [link(path, f"t-SNE {g.label}") if path else f"Skipped for {g.label}: {why}.", ""]
    md += ["### Trajectory anchors after the last stage (ego frame, x forward)", ""]
    md += [] if dell else ["Skipped: no DeLL-family runs.", ""]
    for g in dell:
        path, why = _plot_anchors(g, plots)
        md += [link(path, f"anchors {g.label}") if path else f"Skipped for {g.label}: {why}.", ""]

    report = out_dir / "report.md"
    text = "\n".join(md).rstrip() + "\n"
    atomic_write(report, lambda f: f.write(text.encode()))
    return report

