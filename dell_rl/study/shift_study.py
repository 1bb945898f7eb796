"""Robustness to sensor confounders the policy never saw: ``dell shift-study``.

The paper's causal claim: the front-door adjustment makes DeLL robust to "sensor noise or
environmental changes". This study measures it on trained runs (``dell task`` / ``dell
lifelong`` run directories, trained with the env's confounders off). Every run drives the same
evaluation routes (``seed``, ``routes_per_ability`` of each ability it learned) once clean and
once per strength ``s``, with every confounder of :class:`~dell_rl.envs.config.Confounders`
set to ``s`` times :data:`SHIFT_UNIT` (dropout capped at 1). The route set is the same at every
level, so a run's drop is the mean of per-route differences (success clean minus success
shifted), not a difference of two independent samples.

Runs are grouped into models by a label (``LABEL=RUN_DIR``, or the strategy the run records):
the runs of one model are its seeds. Per model and level: the success rate (mean over runs of
the run's SR) and the drop from clean, each with a 95 % interval from
:func:`~dell_rl.study.statistics.seed_route_replicates` (seeds, then routes within each seed);
from the second model on, its drop minus the first model's, with the interval of the difference
of two independent bootstraps: the comparison the paper's claim is about.

The spurious cue (``cue=True``, ``dell shift-study --cue``): runs trained with the env's brake
cue (``data.env.confounders.brake_cue``: lit exactly when the expert brakes in every frame they
learned from, :class:`~dell_rl.envs.config.Confounders`) drive the same routes with the cue
following the expert (the env computes the expert's plan at every step, as when collecting:
the training distribution, and the reference level), with the cue lit at random (the
evaluation the run's own config gets) and without it (:data:`CUE_LEVELS`). A model that learned
the cue instead of its cause loses success from the first level to the other two; runs trained
without the cue may be given as the control.

Directory ``OUT``::

    runs/<hash>.json           one run's evaluations at every level (every route's success), by
                               the run directory's path; read back when the routes, the levels and
                               the checkpoint (its sha256) are the same
    shift_study.json           settings, every run's levels, the per-model summary
    shift_study.md             the table

Example:
    >>> from dell_rl.study.shift_study import confounders_at
    >>> confounders_at(2.0)
    {'bev_noise': 0.2, 'object_noise': 1.0, 'object_dropout': 0.2, 'position_jitter': 1.0}
    >>> confounders_at(0.0)["bev_noise"]
    0.0
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dell_rl.data.atomic import atomic_write, write_json_atomic
from dell_rl.data.keys import ABILITIES
from dell_rl.data.provenance import versions
from dell_rl.envs.config import SENSOR_NOISE, Confounders
from dell_rl.evaluation import evaluate
from dell_rl.study.run_policy import load_run
from dell_rl.study.statistics import (
    MISSING,
    percentile_interval,
    seed_route_bootstrap,
    seed_route_replicates,
)
from dell_rl.trainers import CHECKPOINT_FILE

__all__ = ["CUE_LEVELS", "DEFAULT_STRENGTHS", "REPORT_FILE", "SHIFT_UNIT", "SUMMARY_FILE", "confounders_at",
           "markdown_table", "run_shift_study", "summarize_shifts", "trained_abilities"]

logger = logging.getLogger(__name__)

#: the confounders at strength 1: BEV noise std 0.1 (of the [0, 1] raster), object position /
#: velocity noise 0.5 m (m/s), 10 % of the objects dropped per frame, a per-episode offset of
#: the whole BEV / object frame with std 0.5 m
SHIFT_UNIT: dict[str, float] = {"bev_noise": 0.1, "object_noise": 0.5, "object_dropout": 0.1,
                                "position_jitter": 0.5}
DEFAULT_STRENGTHS = (1.0, 2.0)
#: the levels of the spurious-cue study: name, the brake cue on or off, whether the env labels
#: every step with the expert (and so lights the cue exactly when the expert brakes)
CUE_LEVELS: tuple[tuple[str, bool, bool], ...] = (
    ("with the expert's cue", True, True),
    ("with a random cue", True, False),
    ("without the cue", False, False),
)
SUMMARY_FILE = "shift_study.json"
REPORT_FILE = "shift_study.md"


def confounders_at(strength: float, unit: Mapping[str, float] = SHIFT_UNIT) -> dict[str, float]:
    """The ``confounders:`` env section at ``strength`` (each of ``unit`` times it, dropout <= 1)."""
    if isinstance(strength, bool) or not isinstance(strength, (int, float)) or not math.isfinite(strength) \
            or strength < 0:
        raise ValueError(f"a shift strength must be a finite number >= 0, got {strength!r}")
    unknown = sorted(set(unit) - set(SENSOR_NOISE))
    if unknown:
        raise ValueError(f"unknown confounders {unknown} in the shift unit; known: {', '.join(SENSOR_NOISE)} "
                         "(the brake cue is not a strength: `dell shift-study --cue`)")
    Confounders(**unit)  # negative values fail here, named
    out = {k: float(v) * float(strength) for k, v in unit.items()}
    if "object_dropout" in out:
        out["object_dropout"] = min(out["object_dropout"], 1.0)
    return out


def trained_abilities(run_dir: str | Path) -> list[str]:
    """The abilities a run learned, from its ``results.json`` (``ability`` of a ``dell task``
    run, ``abilities`` of a ``dell lifelong`` run)."""
    path = Path(run_dir) / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: give the directory of a finished `dell task` or "
                                "`dell lifelong` run (or name the abilities to drive)")
    try:
        res = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path} is not valid JSON ({err}); rerun the run or name the abilities") from None
    found = [res["ability"]] if isinstance(res.get("ability"), str) else res.get("abilities")
    if not isinstance(found, list) or not found or any(a not in ABILITIES for a in found):
        raise ValueError(f"{path} names no abilities (neither 'ability' nor 'abilities'); "
                         "name the abilities to drive")
    return list(found)


def _checkpoint_digest(run_dir: Path) -> str | None:
    """sha256 of the run's checkpoint (a run that trained on since is evaluated again)."""
    path = run_dir / CHECKPOINT_FILE
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _cache_file(out: Path, run_dir: Path) -> Path:
    return out / "runs" / f"{hashlib.sha1(str(run_dir.resolve()).encode()).hexdigest()[:16]}.json"


def _levels(settings: dict, trained: Confounders) -> list[dict]:
    """The levels a run drives, as its records keep them: a cue level's ``name``, env
    ``confounders`` and ``expert_labels``; a shift level's ``strength`` and ``confounders``."""
    if settings.get("cue"):
        cue = {k: getattr(trained, k) for k in ("brake_cue_threshold", "brake_cue_rate")}
        return [{"name": name, "confounders": {**cue, "brake_cue": on}, "expert_labels": labels}
                for name, on, labels in CUE_LEVELS]
    return [{"strength": s, "confounders": confounders_at(s, settings["unit"])} for s in [0.0, *settings["strengths"]]]


def level_name(level: Mapping) -> str:
    """A level's name: its own, else ``clean`` / ``at <strength>``."""
    if level.get("name"):
        return str(level["name"])
    return "clean" if level["strength"] == 0 else f"at {level['strength']:g}"


def _evaluate_run(label: str | None, run_dir: Path, settings: dict, workers: int, progress: bool) -> dict:
    run = load_run(run_dir)
    label = label or run["strategy"]
    env = dict(run["config"].data.env)
    trained = Confounders(**dict(env.get("confounders") or {}))
    if trained.sensor_noise or (trained.brake_cue and not settings.get("cue")):
        raise ValueError(f"{run_dir} was trained with confounders on ({trained}): the study measures "
                         "shifts a policy never saw; give runs trained with data.env.confounders off"
                         + ("" if trained.sensor_noise else " (or study its brake cue: --cue)"))
    abilities = settings["abilities"] or trained_abilities(run_dir)
    levels = []
    for level in _levels(settings, trained):
        result = evaluate(run["policy"], abilities, settings["routes_per_ability"], seed=settings["seed"],
                          workers=workers, progress=progress,
                          env_config={**env, "confounders": level["confounders"],
                                      "expert_labels": level.get("expert_labels", False)})
        levels.append({
            **level,
            "success_rate": result.summary["success_rate"],
            "driving_score": result.summary["driving_score"],
            "ability_success_rate": result.summary["ability_success_rate"],
            "routes": [{"ability": r.ability, "seed": r.seed, "success": bool(r.success)}
                       for r in result.records],
        })
        logger.info("shift study: %s (%s) %s: SR %.1f", label, run_dir, level_name(level),
                    result.summary["success_rate"])
    return {"label": label, "run_dir": str(run_dir), "strategy": run["strategy"], "seed": run["seed"],
            "abilities": abilities, "settings": settings, "levels": levels}


def run_shift_study(
    runs: Sequence[tuple[str | None, str | Path]],
    out: str | Path,
    strengths: Sequence[float] = DEFAULT_STRENGTHS,
    routes_per_ability: int = 50,
    seed: int = 0,
    workers: int = 1,
    abilities: Sequence[str] | None = None,
    unit: Mapping[str, float] = SHIFT_UNIT,
    progress: bool = True,
    cue: bool = False,
) -> dict:
    """Evaluate every run clean and at every strength (or, with ``cue``, at the
    :data:`CUE_LEVELS`; ``strengths`` and ``unit`` then play no part); write and return the study
    (module docstring). ``runs`` holds ``(label, run_dir)`` pairs; a ``None`` label is the run's
    strategy. ``abilities`` (default: each run's own) are driven by every run."""
    if not runs:
        raise ValueError("give at least one run directory")
    common = {"routes_per_ability": int(routes_per_ability), "seed": int(seed),
              "abilities": list(abilities) if abilities else None}
    if cue:
        settings = {"cue": True, **common}
    else:
        strengths = [float(s) for s in strengths]
        if not strengths:
            raise ValueError("give at least one shift strength (e.g. 1,2)")
        for s in strengths:
            confounders_at(s, unit)
        if 0.0 in strengths:
            raise ValueError("strength 0 is the clean evaluation every run gets anyway; give strengths > 0")
        settings = {"strengths": strengths, "unit": {k: float(v) for k, v in unit.items()}, **common}
    out = Path(out)
    rows = []
    for label, run_dir in runs:
        run_dir = Path(run_dir)
        cache = _cache_file(out, run_dir)
        weights = _checkpoint_digest(run_dir)
        row = None
        if cache.exists():
            try:
                row = json.loads(cache.read_text())
            except ValueError:  # a file this study did not write whole: evaluate again
                row = None
            if not isinstance(row, dict) or row.get("settings") != settings or row.get("checkpoint") != weights:
                row = None
        if row is None:
            row = {**_evaluate_run(label, run_dir, settings, workers, progress), "checkpoint": weights}
            write_json_atomic(cache, row)
        rows.append({**row, "label": label or row["strategy"]})
    study = {"settings": settings, "runs": rows, "models": summarize_shifts(rows), "versions": versions()}
    write_json_atomic(out / SUMMARY_FILE, study)
    atomic_write(out / REPORT_FILE, lambda f: f.write(markdown_table(study).encode()))
    return study


def summarize_shifts(rows: Sequence[dict], confidence: float = 0.95, n_boot: int = 4000) -> list[dict]:
    """Per label (in first-seen order): runs, SR per level and drop from clean, each as
    ``{"mean", "low", "high"}`` in percent (:func:`~dell_rl.study.statistics.seed_route_bootstrap`); from the second label
    on also ``drop_vs_reference``: its drop minus the first label's, with the interval of the
    difference of two independent bootstraps."""
    labels: dict[str, list[dict]] = {}
    for r in rows:
        labels.setdefault(r["label"], []).append(r)
    out = []
    reference: list[np.ndarray] | None = None
    for index, (label, runs) in enumerate(labels.items()):
        keys_ = [[(x["ability"], x["seed"]) for x in r["levels"][0]["routes"]] for r in runs]
        if any(k != keys_[0] for k in keys_):
            raise ValueError(f"the runs labelled {label!r} drove different routes (abilities, routes per "
                             "ability or evaluation seed differ); label them apart")
        success = [[[100.0 * x["success"] for x in r["levels"][i]["routes"]] for r in runs]
                   for i in range(len(runs[0]["levels"]))]
        levels, drops = [], []
        for i, succ in enumerate(success):
            sr = dict(zip(("mean", "low", "high"), seed_route_bootstrap(succ, confidence, n_boot, index), strict=True))
            level = {"name": level_name(runs[0]["levels"][i]), "success_rate": sr,
                     "per_run": [r["levels"][i]["success_rate"] for r in runs]}
            if i:  # the routes are paired: the mean drop is the difference of the means
                diffs = [[c - x for c, x in zip(cr, xr, strict=True)] for cr, xr in zip(success[0], succ, strict=True)]
                reps = seed_route_replicates(diffs, n_boot, index)
                drops.append(reps)
                low, high = percentile_interval(reps, confidence)
                level["drop"] = {"mean": levels[0]["success_rate"]["mean"] - sr["mean"], "low": low, "high": high}
                if reference is not None and len(reference) >= i:
                    mean = level["drop"]["mean"] - out[0]["levels"][i]["drop"]["mean"]
                    low, high = percentile_interval(reps - reference[i - 1], confidence)
                    level["drop_vs_reference"] = {"mean": mean, "low": low, "high": high,
                                                  "reference": out[0]["label"]}
            levels.append(level)
        if reference is None:
            reference = drops
        out.append({"label": label, "runs": len(runs), "seeds": [r["seed"] for r in runs],
                    "routes_per_run": len(keys_[0]), "abilities": runs[0]["abilities"], "levels": levels})
    return out


def _fmt(v: dict | None) -> str:
    if v is None:
        return MISSING
    return f"{v['mean']:.1f} [{v['low']:.1f}, {v['high']:.1f}]"


def markdown_table(study: dict) -> str:
    """The study's table: per model, SR at every level and the drop from the first, with intervals."""
    models = study["models"]
    names = [lv["name"] for lv in models[0]["levels"]] if models else []
    head = ["model", "runs (seeds)", "routes a run", f"SR {names[0]}" if names else "SR"]
    ref = models[0]["label"] if models else ""
    for name in names[1:]:
        head += [f"SR {name}", f"drop {name}"] + ([f"drop − {ref}'s {name}"] if len(models) > 1 else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in models:
        cells = [m["label"], f"{m['runs']} ({', '.join(str(s) for s in m['seeds'])})",
                 str(m["routes_per_run"]), _fmt(m["levels"][0]["success_rate"])]
        for lv in m["levels"][1:]:
            cells += [_fmt(lv["success_rate"]), _fmt(lv.get("drop"))]
            if len(models) > 1:
                cells.append(_fmt(lv.get("drop_vs_reference")))
        lines.append("| " + " | ".join(cells) + " |")
    settings = study["settings"]
    if settings.get("cue"):
        levels = ("levels: the brake cue lit exactly when the expert brakes (the env labels every step, as "
                  "in collection), lit at random, absent; drops from the first")
    else:
        unit = ", ".join(f"{k} {v:g}" for k, v in settings["unit"].items())
        levels = f"strength 1 = {unit} (`SHIFT_UNIT`)"
    lines += ["", f"Success rates and drops in percent, mean over runs with a 95 % interval from a "
              f"bootstrap over seeds and routes (a difference of drops: two independent bootstraps); {levels}; "
              f"evaluation seed {settings['seed']}, {settings['routes_per_ability']} routes per ability.", ""]
    return "\n".join(lines)
