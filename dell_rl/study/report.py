"""The study report: the paper's Tables 1–3 and figures from a set of run directories.

:func:`write_report` reads the runs (:mod:`dell_rl.study.results`: run directories,
``results.json`` and its schema), groups them by strategy, averages over seeds
(``mean ± 95% CI``, Student t, :func:`~dell_rl.study.statistics.mean_ci`) and writes
``report.md`` with PNG plots under ``plots/`` (:mod:`dell_rl.study.plots`):

- Table 1 per strategy: one row per stage (DS, SR, the abilities' SR, multi-ability mean)
  and its lifelong-metrics row (FR, PFR, FT, BT, Avg DS, Avg SR, Avg Multi-Ab SR);
- Table 2: one row per strategy with the training cost (data ratio, train time relative to
  finetune) and the metrics; ``joint`` is the upper-bound row;
- Table 3: the DeLL ablations;
- plots: SR-matrix heatmaps, per-stage DS / SR / multi-ability SR (paper Fig. 1), knowledge
  space sizes K_f / K_t, a t-SNE of the fused knowledge space samples, the trajectory anchors.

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

import math
import os
import platform
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from dell_rl.data.atomic import atomic_write
from dell_rl.lifelong.metrics import MIN_DENOMINATOR_SUCCESSES, lifelong_metrics, ratio_support
from dell_rl.study.plots import (
    plot_anchors,
    plot_knowledge_spaces,
    plot_per_stage,
    plot_sr_matrix,
    plot_tsne,
)
from dell_rl.study.results import RunGroup, collect_results, group_runs
from dell_rl.study.route_bootstrap import replicate_metrics, run_routes
from dell_rl.study.statistics import format_mean_ci, percentile_interval

__all__ = [
    "ABLATION_ORDER",
    "write_report",
    "comparison_table",
    "comparison_notes",
    "machine_description",
    "shown_metric",
]

#: Table 3's rows (those present), after the finetune baseline when it is present
ABLATION_ORDER = ("dell", "dell-no-ffem", "dell-no-tfem", "dell-no-etd")
#: (metrics key, column title) of the lifelong and overall metrics
METRIC_COLUMNS = (("FR", "FR ↓"), ("PFR", "PFR ↓"), ("FT", "FT ↑"), ("BT", "BT ↑"),
                  ("avg_driving_score", "Avg DS ↑"), ("avg_success_rate", "Avg SR ↑"),
                  ("avg_multi_ability_success_rate", "Avg Multi-Ab SR ↑"))

BT_NOTE = ("the paper's printed BT (52.83 TF++, 79.63 DeLL) does not follow from its own "
           "Table 1 rows: its BT formula applied to those rows gives 54.24 and 61.99 (FR, PFR "
           "and FT do match to 0.01); BT here is the formula as written")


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
        results: results dicts (runs in the order of :func:`~dell_rl.study.results.group_runs`).
        limit: list at most this many runs whose FR / PFR were withheld (``None``: all).
    """
    groups = group_runs(results, check=False)
    out = [
        "FR / PFR (lower is better): the share (%) of a task's success rate (SR) lost by the end "
        "of the run, against its SR right after it was learned (FR) or its best SR before (PFR), "
        "averaged over tasks; negative when a task got better later (below −100 when its SR more "
        "than doubled). FT / BT (higher is better): the mean SR (%) on tasks not learned yet / "
        "already learned, so always in [0, 100]."
    ]
    withheld, undefined, joint = [], [], []
    for g in groups:
        for r in g.runs:
            metrics = _ratio_metrics(r)
            who = f"{g.label} seed {r.get('seed')}"
            if r.get("strategy") == "joint" or all(metrics.get(k) is None for k in ("FR", "PFR", "FT", "BT")):
                joint.append(g.label)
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
    where = {}
    for g in groups:
        routes = sorted({_routes_per_ability(r) for r in g.runs} - {None})
        seeds = sorted({((r.get("config") or {}).get("eval") or {}).get("seed") for r in g.runs} - {None})
        stages = len(g.runs[0].get("sr_matrix") or []) or "?"
        where[g.label] = (f"{'/'.join(str(n) for n in routes)} evaluation route(s) per ability"
                          + (f" (evaluation seed {'/'.join(str(s) for s in seeds)})" if seeds else "")
                          + f" after each of {stages} stage(s)") if routes else "an unknown number of routes"
    seeds = ", ".join(f"{g.label} {len(g.runs)}" for g in groups)
    if len(set(where.values())) == 1:
        behind = f"each SR is over {next(iter(where.values()))}; seeds: {seeds}"
    else:
        behind = "; ".join(f"{g.label}: {len(g.runs)} seed(s), SR over {where[g.label]}" for g in groups)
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
    results = collect_results(results_list, full=False)
    return "\n".join(textwrap.fill(n, width=width, break_on_hyphens=False) for n in notes(results, limit))


# ---------------------------------------------------------------------------------------- tables

def md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A markdown table.

    Example:
        >>> from dell_rl.study.report import md_table
        >>> print(md_table(["a", "b"], [[1, 2]]))
        | a | b |
        |---|---|
        | 1 | 2 |
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _shown(group: RunGroup, key: str) -> list:
    """``metrics[key]`` of every seed of ``group`` as the tables print it (``None`` where
    missing or withheld, :func:`shown_metric`)."""
    return [shown_metric(r, key) for r in group.runs]


def _cells(values: Iterable[float | None]) -> str:
    return format_mean_ci([None if v is None or (isinstance(v, float) and math.isnan(v)) else v
                           for v in values])


def _table1(group: RunGroup) -> str:
    """Table 1 of one strategy: per-stage rows, then its lifelong-metrics row."""
    abilities = group.abilities
    sr = np.array([r["sr_matrix"] for r in group.runs], dtype=float)  # [seeds, stages, abilities]
    ds, srate = group.stage_values("driving_score"), group.stage_values("success_rate")
    ma = group.stage_values("multi_ability_success_rate")
    rows = []
    for i in range(sr.shape[1]):
        rows.append([group.stage_label(i), _cells(ds[:, i]), _cells(srate[:, i]),
                     *(_cells(sr[:, i, j]) for j in range(len(abilities))), _cells(ma[:, i])])
    stages = md_table(["After task", "DS", "SR", *abilities, "Multi-Ab Mean"], rows)
    metrics = md_table([title for _, title in METRIC_COLUMNS],
                        [[_cells(_shown(group, key)) for key, _ in METRIC_COLUMNS]])
    return f"{stages}\n\nLifelong metrics:\n\n{metrics}"


def _probe_table(group: RunGroup) -> str | None:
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
        rows.append([group.stage_label(i), *cells, drift, params])
    return md_table(["After task", *abilities, "TKS anchor drift mean / max", "Trainable params"], rows)


def _component_table(group: RunGroup) -> tuple[str, str] | None:
    """``(spaces, table)``: per stage and ability (mean over seeds), per knowledge space (TKS, then FKS): the share
    of its probe frames on components born in its own task and the share still on the component
    of its own task's end (:class:`~dell_rl.study.probes.ComponentTasks`). None when the runs
    recorded no shares (not DeLL, or from before them)."""
    spaces = [r["stages"][i]["probes"].get("knowledge_spaces") if r["stages"][i].get("probes") else None
              for r in group.runs for i in range(len(r["stages"]))]
    if group.is_joint or not spaces or not all(spaces):
        return None
    names = [n for n in ("trajectory", "feature") if all(n in s for s in spaces)]
    rows = []
    for i in range(len(group.runs[0]["stages"])):
        cells = []
        for j, ability in enumerate(group.abilities):
            if j > i:
                cells.append("")
                continue
            shares = [[r["stages"][i]["probes"]["knowledge_spaces"][n][ability] for r in group.runs]
                      for n in names]
            cells.append(" · ".join(f"{100 * np.mean([g['own_task'] for g in got]):.0f} / "
                                    f"{100 * np.mean([g['same_component'] for g in got]):.0f} %"
                                    for got in shares))
        rows.append([group.stage_label(i), *cells])
    title = " · ".join({"trajectory": "TKS", "feature": "FKS"}[n] for n in names)
    return title, md_table(["After task", *group.abilities], rows)


def _time_ratios(group: RunGroup, finetune: RunGroup | None) -> list[float | None]:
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


def _table2(groups: Sequence[RunGroup]) -> str:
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
            *(_cells(_shown(g, k)) for k in ("FR", "PFR", "FT", "BT")),
            *(_cells(_shown(g, k)) for k in ("avg_driving_score", "avg_success_rate",
                                            "avg_multi_ability_success_rate")),
            str(len(g.runs)),
        ])
    return md_table(["Method", "Data", "Time", "Train time (s)", "FR ↓", "PFR ↓", "FT ↑", "BT ↑",
                      "DS ↑", "SR ↑", "Multi-Ability ↑", "Seeds"], rows)


def seed_route_table(groups: Sequence[RunGroup], n_boot: int = 1000) -> tuple[str, list[str]]:
    """Table 2's lifelong metrics with 95 % intervals over seeds *and* routes
    (:mod:`dell_rl.study.route_bootstrap`), and a note per strategy left out.

    A cell is ``mean [low, high]``: the mean over seeds as Table 2 prints it and the percentile
    interval of the replicates; "—" where Table 2 withholds the value (an FR / PFR over too few
    successful routes) or a seed's per-route records are missing.
    """
    rows, left_out = [], []
    for g in groups:
        if g.is_joint:
            continue
        routes = [run_routes(r) for r in g.runs]
        why = next((w for w in routes if isinstance(w, str)), None)
        if why is not None:
            left_out.append(f"{g.label}: {why}")
            continue
        reps = replicate_metrics(routes, n_boot=n_boot)
        cells = []
        for key, _ in METRIC_COLUMNS:
            shown = _shown(g, key)
            if any(v is None for v in shown) or np.isnan(reps[key]).any():
                cells.append("—")
                continue
            low, high = percentile_interval(reps[key])
            cells.append(f"{np.mean(shown):.2f} [{low:.2f}, {high:.2f}]".replace("-", "−"))
        rows.append([g.label, *cells, str(len(g.runs))])
    table = md_table(["Method", *(title for _, title in METRIC_COLUMNS), "Seeds"], rows) if rows else ""
    return table, left_out


def _ablation_table(groups: Sequence[RunGroup]) -> str | None:
    """Table 3 (DeLL ablations present, after the finetune baseline), or None without ablations."""
    if not any(g.strategy in ABLATION_ORDER[1:] for g in groups):
        return None
    keys = ("avg_driving_score", "avg_success_rate", "avg_multi_ability_success_rate", "FR",
            "PFR", "BT", "FT")
    rows = [[g.label, *(_cells(_shown(g, k)) for k in keys), str(len(g.runs))]
            for g in groups if g.strategy in ("finetune", *ABLATION_ORDER) and not g.is_joint]
    return md_table(["Method", "Avg DS ↑", "Avg SR ↑", "Avg Multi-Ab SR ↑", "FR ↓", "PFR ↓",
                      "BT ↑", "FT ↑", "Seeds"], rows)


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
    groups = group_runs(collect_results(results_list, full=False), check=False)
    header = ["strategy", "seeds", "FR", "PFR", "FT", "BT", "Avg DS", "Avg SR", "Avg MA-SR"]
    table = [header] + [[g.label, str(len(g.runs)), *(_cells(_shown(g, k)) for k, _ in METRIC_COLUMNS)]
                        for g in groups]
    widths = [max(len(row[c]) for row in table) for c in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip()
                     for row in table)


# ---------------------------------------------------------------------------------------- report

def _where(results: Mapping, out_dir: Path) -> str:
    """The run directory of ``results`` relative to the report (``(in memory)`` without one)."""
    if "run_dir" not in results:
        return "(in memory)"
    try:
        return Path(os.path.relpath(results["run_dir"], out_dir)).as_posix()
    except ValueError:  # another drive
        return str(results["run_dir"])


def _reading(groups: Sequence[RunGroup], machine: str | None, out_dir: Path) -> str:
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
    groups = group_runs(collect_results(run_dirs_or_results))
    out_dir = Path(out_dir)
    plots = out_dir / "plots"
    plots.mkdir(parents=True, exist_ok=True)

    def link(path: Path, alt: str) -> str:
        return f"![{alt}]({path.relative_to(out_dir).as_posix()})"

    md = [f"# {title}", "", _reading(groups, machine, out_dir), "",
          "## Strategies compared (Table 2 layout)", "", "Data: frames trained on / frames finetune sees; Time: train wall time / finetune's "
          "(same seed).", "", _table2(groups), "",
          "\n".join(f"- {n}" for n in notes([r for g in groups for r in g.runs])), ""]
    boot, left_out = seed_route_table(groups)
    md += ["## Intervals over seeds and routes", "",
           "Table 2's lifelong metrics with 95 % percentile intervals from a bootstrap that draws a "
           "strategy's seeds, then each drawn seed's evaluation routes of every ability (the same "
           "draw at every stage), and recomputes the metrics (1000 replicates); Table 2's ± is a "
           "Student-t interval over seeds alone. With one seed the interval covers the routes only.", ""]
    md += [boot if boot else "No lifelong run with its per-route records (`eval/stage_<i>.json`).", ""]
    md += [f"- left out: {w}" for w in left_out] + ([""] if left_out else [])
    ablation = _ablation_table(groups)
    md += ["## Ablations (Table 3 layout)", ""]
    md += [ablation if ablation else "No ablation runs (dell-no-ffem / dell-no-tfem / dell-no-etd).", ""]

    md += ["## Per-strategy results (Table 1 layout)", ""]
    for g in groups:
        md += [f"### {g.label} ({len(g.runs)} seed(s): {', '.join(str(s) for s in g.seeds)})", "",
               _table1(g), "", link(plot_sr_matrix(g, plots), f"SR matrix {g.label}"), ""]
        probes = _probe_table(g)
        if probes:
            md += ["Forgetting probes (open loop, fixed expert frames per ability; per earlier ability: "
                   "plan displacement, target-speed change, frames selecting another anchor or mode, "
                   "since its own task; mean over seeds):", "", probes, ""]
        components = _component_table(g)
        if components:
            md += [f"Knowledge-space components ({components[0]}; per ability: % of its probe frames "
                   "on components born in its own task / % still on the component they took at the "
                   "end of its own task; mean over seeds):", "", components[1], ""]

    md += ["## Figures", "", "### DS, SR and multi-ability SR per stage", ""]
    per_stage = plot_per_stage(groups, plots)
    md += [link(per_stage, "per-stage metrics") if per_stage else
           "Skipped: no lifelong (non-joint) runs.", ""]
    md += ["### Knowledge-space sizes K_f, K_t per stage", ""]
    ks = plot_knowledge_spaces(groups, plots)
    md += [link(ks, "knowledge spaces") if ks else
           "Skipped: no run recorded knowledge_spaces (only DeLL-family models have them).", ""]

    dell = [g for g in groups if g.is_dell_family]
    md += ["### t-SNE of the fused knowledge-space samples", ""]
    md += [] if dell else ["Skipped: no DeLL-family runs.", ""]
    for g in dell:
        path, why = plot_tsne(g, plots, tsne_max_points, tsne_perplexity, tsne_max_iter)
        md += [link(path, f"t-SNE {g.label}") if path else f"Skipped for {g.label}: {why}.", ""]
    md += ["### Trajectory anchors after the last stage (ego frame, x forward)", ""]
    md += [] if dell else ["Skipped: no DeLL-family runs.", ""]
    for g in dell:
        path, why = plot_anchors(g, plots)
        md += [link(path, f"anchors {g.label}") if path else f"Skipped for {g.label}: {why}.", ""]

    report = out_dir / "report.md"
    text = "\n".join(md).rstrip() + "\n"
    atomic_write(report, lambda f: f.write(text.encode()))
    return report

