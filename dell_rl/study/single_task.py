"""One ability learned as a first task and evaluated closed loop: ``dell task``.

The quickest experiment on a model, a loss setting or DAgger: train one ability the way the
lifelong protocol trains task 1 (the aux stage, then the main stage of ``train:``; with
``dagger`` the config's DAgger rounds during the main stage), then drive the ability's fixed
evaluation routes. No other ability is trained or evaluated, so there is no forgetting to
measure; :mod:`dell_rl.study.dagger_study` builds its comparison from such runs.

Run directory::

    results.json   success rate, driving score, route completion, infractions, frames, times
    checkpoint.pt  the model after its task (``dell eval --run RUN_DIR`` drives it again)
    eval.json      every evaluation route
    logs/          the trainer's logger
    dagger/        with ``dagger``: the run's DAgger storage

A run directory with a ``results.json`` of the same config, strategy, ability, seed and DAgger
setting is read back (of another: refused); an interrupted run is cleared and done from the
start (one task: minutes on a CPU); a directory holding anything else is refused.

Under torchrun every rank trains (:mod:`dell_rl.trainers.distributed`); rank 0 alone clears,
evaluates and writes, and every rank returns its row.

Example:
    >>> from dell_rl.study.single_task import run_single_task
    >>> row = run_single_task("default", "finetune", "Merge", 0, "runs/task/Merge")  # doctest: +SKIP
    >>> row["success_rate"], row["frames_seen"]  # doctest: +SKIP
    (60.0, 3040)
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Mapping, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

from dell_rl.data.atomic import directory_lock, write_json_atomic
from dell_rl.data.provenance import versions
from dell_rl.evaluation import evaluate
from dell_rl.lifelong import make_strategy, parse_strategies
from dell_rl.study.config import StudyConfig, load_config
from dell_rl.study.protocol import RESULTS_FILE, model_for, open_tasks
from dell_rl.study.report import md_table
from dell_rl.trainers import (
    CHECKPOINT_FILE,
    CheckpointError,
    LifelongTrainer,
    World,
    current_world,
    rank_batch_size,
    save_checkpoint,
)
from dell_rl.trainers.dagger import DaggerRounds, round_epochs

__all__ = ["run_single_task", "train_and_evaluate"]

logger = logging.getLogger(__name__)

#: what a run directory holds (an interrupted run with anything else in it is refused, not cleared)
_RUN_ENTRIES = {RESULTS_FILE, CHECKPOINT_FILE, "eval.json", "logs", "dagger"}


def train_and_evaluate(cfg: StudyConfig, strategy_name: str, ability: str, seed: int, data,
                       run_dir: Path, *, dagger: bool, routes: int, progress: bool) -> dict[str, Any] | None:
    """Train ``ability`` as a first task on ``data`` (with DAgger rounds or not), evaluate it;
    writes ``run_dir/eval.json`` and returns the run's row (under torchrun: rank 0 evaluates,
    writes and returns it, the other ranks return None)."""
    strategy = make_strategy(strategy_name, cfg.strategy_config(strategy_name))
    if strategy.joint:
        raise ValueError("joint trains on every task at once; a single-task run needs a lifelong strategy")
    model = model_for(cfg, strategy, seed)
    rounds = None
    if dagger:
        round_epochs(cfg.dagger, cfg.train.epochs)  # a schedule that cannot run fails now
        rounds = DaggerRounds(cfg.dagger, run_dir / "dagger", cfg.data.env, seed)
    trainer = LifelongTrainer(model, strategy, cfg.train, seed=seed, log_dir=run_dir / "logs",
                              dagger=rounds, progress=progress)
    stats = trainer.train_task(0, ability, data, [])
    state = trainer.state_dict()  # a collective under torchrun
    world = trainer.world
    if not world.main:
        return None
    save_checkpoint(run_dir / CHECKPOINT_FILE,
                    {"trainer": state, "config": cfg.to_dict(), "config_name": cfg.name,
                     "strategy": strategy_name,
                     "seed": seed, "ability": ability}, config_hash=f"{cfg.hash()}-{strategy_name}-{seed}")
    policy = strategy.eval_policy(model.driving_copy())
    ev = cfg.eval
    result = evaluate(policy, [ability], routes, seed=ev.seed, workers=ev.workers,
                      env_config=cfg.data.env, progress=progress, backend=ev.backend,
                      device=trainer.device)
    write_json_atomic(run_dir / "eval.json", result.to_dict())
    s = result.summary
    return {
        "ability": ability, "seed": seed, "strategy": strategy_name,
        "success_rate": s["ability_success_rate"][ability],
        "driving_score": s["ability_driving_score"][ability],
        "route_completion": s["route_completion"],
        "infraction_counts": s["infraction_counts"],
        "routes": routes,
        "expert_frames": len(data),
        "dagger_frames": rounds.frames if rounds else 0,
        "frames_seen": stats["frames_seen"],
        "knowledge_spaces": stats["knowledge_spaces"],
        "train_wall_time_s": stats["wall_time_s"],
        "eval_wall_time_s": result.config["wall_time"],
        "dagger_rounds": rounds.records if rounds else [],
    }


def run_single_task(config: StudyConfig | str | Path, strategy: str, ability: str, seed: int,
                    out_dir: str | Path, *, data=None, dagger: bool | None = None, routes: int | None = None,
                    extra: Mapping[str, Any] | None = None, progress: bool = True) -> dict[str, Any]:
    """Run (or read back) one single-task run (module docstring) in ``out_dir``.

    Args:
        config: a :class:`StudyConfig`, config name or YAML path.
        strategy: a lifelong strategy name (its model and eval policy).
        ability: the ability to learn.
        seed: the run seed.
        out_dir: the run directory.
        data: the frames to train on (default: the config's storage of ``ability``).
        dagger: run the config's DAgger rounds (True) or not (False); None: as its
            ``dagger.enabled`` says.
        routes: evaluation routes (default ``eval.routes_per_ability``).
        extra: entries added to the row before it is written.
        progress: progress bars.

    Raises:
        DirectoryBusyError: another process is writing ``out_dir`` (two runs sharing one
            directory would clear and overwrite each other's files).
    """
    cfg = config if isinstance(config, StudyConfig) else load_config(config)
    dagger = cfg.dagger.enabled if dagger is None else bool(dagger)
    (strategy,) = parse_strategies(strategy)
    if ability not in cfg.abilities:
        raise ValueError(f"{ability!r} is not an ability of the config ({', '.join(cfg.abilities)})")
    out = Path(out_dir)
    rank_batch_size(cfg.train, World.from_env())  # torchrun: a batch the ranks cannot share fails before any write
    world = current_world(cfg.train.device)
    with directory_lock(out) if world.main else nullcontext(out):
        row = _run_locked(cfg, strategy, ability, int(seed), out, data, dagger, routes, extra, progress)
    return world.broadcast(row)


def _run_locked(cfg: StudyConfig, strategy: str, ability: str, seed: int, out: Path, data, dagger: bool,
                routes: int | None, extra: Mapping[str, Any] | None, progress: bool) -> dict[str, Any]:
    done = out / RESULTS_FILE
    if done.exists():
        row = json.loads(done.read_text())
        same = (StudyConfig.from_dict(row.get("config"), cfg.name).hash() == cfg.hash()
                and (row.get("strategy"), row.get("ability"), row.get("seed")) == (strategy, ability, int(seed))
                and bool(row.get("dagger_rounds")) == bool(dagger))
        if not same:
            raise CheckpointError(
                f"{out} holds a finished run of another config, strategy, ability, seed or DAgger "
                "setting; choose another output directory (--out)"
            )
        return row
    if data is None:
        data = open_tasks(cfg, [ability])[ability]
    world = current_world()
    if out.exists():  # an interrupted run: redone from the start
        foreign = sorted(p.name for p in out.iterdir() if p.name not in _RUN_ENTRIES)
        if foreign:
            raise CheckpointError(
                f"{out} is not a run directory (it holds {', '.join(foreign[:5])}); choose another "
                "output directory (--out)"
            )
    world.barrier()  # every rank has looked before rank 0 clears the directory
    if world.main and out.exists():
        shutil.rmtree(out)
    logger.info("%s %s seed %d%s -> %s", strategy, ability, seed, " with DAgger" if dagger else "", out)
    row = train_and_evaluate(cfg, strategy, ability, int(seed), data, out, dagger=dagger,
                             routes=int(routes or cfg.eval.routes_per_ability), progress=progress)
    if row is None:  # not rank 0
        return None
    row.update(extra or {})
    write_json_atomic(done, {**row, "versions": versions(), "config": cfg.to_dict()})
    return row


def _task_rows(roots: str | Path | Sequence[str | Path], evaluation: str | None = None) -> list[dict]:
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    rows = []
    for root in roots:
        for path in sorted(Path(root).rglob(RESULTS_FILE)):
            row = json.loads(path.read_text())
            if not {"ability", "strategy", "success_rate", "routes"} <= set(row):
                continue
            rows.append(row if evaluation is None else _evaluated_again(row, path, evaluation))
    if not rows:
        where = ", ".join(str(r) for r in roots)
        raise ValueError(f"no dell task results.json under {where}; run `dell task --out {roots[0]}/...` first")
    return sorted(rows, key=lambda r: (r["ability"], r["strategy"], r["seed"]))


def _eval_summary(eval_json: Path, fix: str) -> dict:
    """The ``summary`` of a ``dell eval --out`` file, read once, with its per-ability SRs as
    floats; raises ValueError naming the file and ``fix`` when it is not such a summary."""
    try:
        summary = json.loads(Path(eval_json).read_text())["summary"]
        success = {str(k): float(v) for k, v in summary["ability_success_rate"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{eval_json} is not a `dell eval --out` summary with per-ability SRs ({err}); "
                         f"{fix}") from err
    return {**summary, "ability_success_rate": success}


def ceiling_by_ability(eval_json: str | Path) -> dict[str, float]:
    """Per-ability SR of a ``dell eval`` summary (``--out FILE.json``), e.g. the ``expert_plan``
    ceiling that every learned-policy table reports beside it. Raises ValueError naming the file
    when it is not such a summary."""
    return _eval_summary(eval_json, "write one with `dell eval --policy expert_plan --out FILE.json`")[
        "ability_success_rate"]


def _evaluated_again(row: dict, path: Path, name: str) -> dict:
    """``row`` with SR and routes of the ``dell eval --run RUN_DIR --out RUN_DIR/<name>`` file
    beside its ``results.json`` (another evaluation seed of the same checkpoint)."""
    again = path.parent / name
    how = (f"write it with `dell eval --run {path.parent} --abilities {row['ability']} "
           f"--routes-per-ability 50 --seed S --out {again}`")
    if not again.is_file():
        raise ValueError(f"{path.parent} has no {name}; {how}")
    summary = _eval_summary(again, how)
    success = summary["ability_success_rate"]
    if row["ability"] not in success:
        raise ValueError(f"{again} evaluates {', '.join(success)}, not {row['ability']}; "
                         f"rerun it with --abilities {row['ability']}")
    routes = (summary.get("ability_num_routes") or {}).get(row["ability"])
    if not isinstance(routes, int):
        raise ValueError(f"{again} does not say how many {row['ability']} routes it drove "
                         f"(summary.ability_num_routes); {how}")
    return {**row, "success_rate": success[row["ability"]], "routes": routes}


def task_summary(roots: str | Path | Sequence[str | Path], ceiling: str | Path | None = None,
                 evaluation: str | None = None) -> str:
    """Markdown table of the single-task runs under ``roots`` (one directory or several) by
    ability and strategy: the run seeds, their SRs, the mean SR and the total of routes behind
    it, so that a row says at a glance whether it stands on the three seeds × 50 routes a
    finding needs. ``ceiling``: a ``dell eval --policy expert_plan --out`` file whose
    per-ability SR is put beside each row. ``evaluation``: the name of a ``dell eval --run``
    output in every run directory (e.g. ``eval_seed2.json``, another evaluation seed of the same
    checkpoints), whose SR and routes replace the run's own; a run without it raises ValueError.

    Example:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> root = Path(tempfile.mkdtemp())
        >>> for seed, sr in ((1, 90.0), (2, 80.0)):
        ...     run = root / f"seed_{seed}"; run.mkdir()
        ...     _ = (run / "results.json").write_text(json.dumps({"ability": "Merge", "strategy": "finetune",
        ...         "seed": seed, "success_rate": sr, "routes": 50}))
        >>> print(task_summary(root).splitlines()[-1])
        | Merge | finetune | 1, 2 | 90, 80 | 85.0 | 100 |
    """
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in _task_rows(roots, evaluation):
        groups.setdefault((r["ability"], r["strategy"]), []).append(r)
    ceilings = ceiling_by_ability(ceiling) if ceiling is not None else None
    head = ["ability", "strategy", "run seeds", "SR % by seed", "mean SR %", "routes"]
    cells = [[ability, strategy, ", ".join(str(r["seed"]) for r in rs),
              ", ".join(f"{r['success_rate']:.0f}" for r in rs),
              f"{sum(r['success_rate'] for r in rs) / len(rs):.1f}", sum(int(r["routes"]) for r in rs)]
             for (ability, strategy), rs in groups.items()]
    if ceilings is not None:
        head.append("ceiling SR %")
        for row in cells:
            row.append(f"{ceilings[row[0]]:.0f}" if row[0] in ceilings else "—")
    return md_table(head, cells)


def task_table(roots: str | Path | Sequence[str | Path]) -> str:
    """Markdown table of every single-task run under ``roots`` (each ``results.json`` that
    ``dell task`` wrote): ability, strategy, seed, evaluation seed and routes, SR, DS,
    infractions, expert and DAgger frames, samples trained, epochs, training and evaluation wall time; sorted by
    ability, strategy and seed. Raises ValueError when ``roots`` hold none.
    """
    rows = _task_rows(roots)
    head = ["ability", "strategy", "seed", "eval seed", "routes", "SR %", "DS %", "infractions",
            "expert frames", "DAgger frames", "samples", "epochs", "train s", "eval s"]
    cells = []
    for r in rows:
        cfg = r.get("config") or {}
        train = cfg.get("train", {})
        infr = ", ".join(f"{k} {v}" for k, v in sorted(r.get("infraction_counts", {}).items())) or "none"
        epochs = int(train.get("epochs_aux", 0)) + int(train.get("epochs", 0))
        cells.append([r["ability"], r["strategy"], r["seed"], cfg.get("eval", {}).get("seed", "?"), r["routes"],
                      f"{r['success_rate']:.1f}", f"{r['driving_score']:.1f}", infr, r.get("expert_frames", "?"),
                      r.get("dagger_frames", 0), r.get("frames_seen", "?"), epochs,
                      f"{r.get('train_wall_time_s', float('nan')):.0f}",
                      f"{r.get('eval_wall_time_s', float('nan')):.0f}"])
    return md_table(head, cells)
