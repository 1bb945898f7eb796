"""One lifelong run (paper §4): train task after task, evaluate all abilities after each.

:func:`run_lifelong` is what ``dell lifelong`` runs::

    open the task storages (data.dir/<ability>/, lifelong order)
    build the strategy's model (seeded)
    for task i:  train (LifelongTrainer: stages, DPMM refits, checkpoints every epoch)
                 evaluate the policy closed-loop on every ability's fixed evaluation routes
                 → SR[i, :], DS[i, :], the stage summary
    metrics (FR, PFR, FT, BT, Avg DS / SR / MA-SR) → results.json, the run's artifacts

``joint`` trains once on every task's frames and is evaluated once (one SR row).

Run directory (``RUN_DIR``)::

    results.json              the run's results (schema in the README and dell_rl.study.results)
    report.md, plots/         the run's own report: tables, SR heatmap, per-stage curves and,
                              for DeLL, K_f / K_t, the t-SNE of the FKS samples, the anchors
    checkpoint.pt             the latest checkpoint (resume with resume=True / --resume)
    dagger/<ability>/         with a dagger: section, the run's DAgger frames (task storages)
    logs/                     torchrl logger output (CSV by default)
    eval/stage_<i>.json       every route of every evaluation
    fks_samples.npz           DeLL: fused features of sampled frames per task (for the t-SNE)
    trajectory_anchors.npz    DeLL: the trajectory anchors after each task

A run killed at any point (mid-epoch, mid-evaluation) and resumed ends with the same
``results.json``, wall times aside. The run directory records what it is a run of: its
checkpoint holds the config, the strategy and the seed (:func:`recorded_run`), so
``dell lifelong --resume RUN_DIR`` needs nothing else.

Under ``torchrun --nproc_per_node N`` every rank runs this function: all ranks train
(:mod:`dell_rl.trainers.distributed`), rank 0 alone takes the directory lock, evaluates,
computes the artifacts and probes, and writes the checkpoint, ``results.json`` and the report
while the others wait; every rank returns rank 0's results. A resumed run loads the same
checkpoint on every rank and must have the same ``N`` (refused otherwise).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dell_rl.collectors.env_factory import config_hash
from dell_rl.data import keys
from dell_rl.data.atomic import atomic_write, directory_lock, write_json_atomic
from dell_rl.data.provenance import versions
from dell_rl.data.storage import StorageError, TaskStorage
from dell_rl.data.stream import ConcatFrames
from dell_rl.evaluation import evaluate
from dell_rl.lifelong import Strategy, lifelong_metrics, make_strategy, summary
from dell_rl.modules import BaselineModel, DeLLModel, make_model
from dell_rl.study.config import StudyConfig, load_config
from dell_rl.study.probes import PlanProbes
from dell_rl.study.report import machine_description, write_report
from dell_rl.study.results import RESULTS_FILE
from dell_rl.trainers import (
    CHECKPOINT_FILE,
    CheckpointError,
    LifelongTrainer,
    World,
    current_world,
    fused_features,
    load_checkpoint,
    protocol_stages,
    rank_batch_size,
    save_checkpoint,
)
from dell_rl.trainers.dagger import DaggerRounds, round_epochs
from dell_rl.trainers.distributed import ONE_PROCESS
from dell_rl.trainers.refit import read_key, sample_rows

__all__ = ["REPORT_FILE", "RESULTS_FILE", "model_for", "open_tasks", "recorded_run", "run_lifelong"]

logger = logging.getLogger(__name__)

#: the run's own report (its plots go to plots/ beside it)
REPORT_FILE = "report.md"


def open_tasks(cfg: StudyConfig, abilities: Sequence[str] | None = None) -> dict[str, TaskStorage]:
    """The task storages of the study (or of some of its ``abilities``), checked against its
    env config and perturbation setting."""
    root = cfg.data_dir
    how = f"collect them with `dell collect --config {cfg.name}` (and the same --set data.… overrides)"
    out = {}
    for ability in abilities or cfg.abilities:
        path = root / ability
        if not (path / "meta.json").exists():
            raise StorageError(f"no task storage for {ability} at {path}; {how}")
        st = TaskStorage.open(path)
        if st.meta.get("config_hash") != config_hash(cfg.data.env):
            raise StorageError(
                f"{path} was collected with another env config than the config's data.env; "
                f"collect into a new data.dir ({how})"
            )
        recorded = st.meta.get("perturbation")
        wanted = cfg.data.perturbation
        if not wanted.matches(recorded):
            raise StorageError(
                f"{path} was collected with perturbation {recorded}, the config's "
                f"data.perturbation is {wanted.to_dict()}; collect into a new data.dir ({how})"
            )
        if len(st) < 2:
            raise StorageError(f"{path} holds {len(st)} frames; {how}")
        out[ability] = st
    return out


def model_for(cfg: StudyConfig, strategy: Strategy, seed: int) -> BaselineModel:
    """The strategy's model for the config's observation, initialised from ``seed``."""
    model_cfg = cfg.model.replace(architecture=strategy.architecture, **strategy.model_overrides)
    torch.manual_seed(seed)
    return make_model(model_cfg, cfg.data.observation)


def _tensor_bytes(obj) -> int:
    """Bytes of the tensors and arrays inside nested dicts / lists (other values count 0)."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def _memory_bytes(model: BaselineModel) -> int:
    """Bytes of what DeLL keeps beyond its weights: anchor tables and DPMM memos (their tensors;
    a function of the run, unlike the size of their pickle)."""
    if not isinstance(model, DeLLModel):
        return 0
    total = 0
    for space in (model.feature_space, model.trajectory_space):
        total += sum(b.numel() * b.element_size() for b in space.buffers())
        total += _tensor_bytes(space.get_extra_state())
    return total


class _Run:
    """The state of one run and the steps that advance it (kept small and checkpointable)."""

    def __init__(self, cfg: StudyConfig, strategy_name: str, seed: int, out_dir: Path,
                 progress: bool, world: World = ONE_PROCESS) -> None:
        self.cfg, self.seed, self.out, self.progress = cfg, int(seed), Path(out_dir), progress
        self.world = world
        self.strategy_name = strategy_name
        self.strategy = make_strategy(strategy_name, cfg.strategy_config(strategy_name))
        self.hash = f"{cfg.hash()}-{strategy_name}-{self.seed}"
        self.storages = open_tasks(cfg)
        self.model = model_for(cfg, self.strategy, self.seed)
        self.dagger = (DaggerRounds(cfg.dagger, self.out / "dagger", cfg.data.env, self.seed)
                       if cfg.dagger.enabled else None)
        if self.dagger is not None:
            round_epochs(cfg.dagger, cfg.train.epochs)  # a schedule that cannot run fails now
        self.trainer = LifelongTrainer(self.model, self.strategy, cfg.train, seed=self.seed,
                                       log_dir=self.out / "logs", save_checkpoint=self._save,
                                       dagger=self.dagger, progress=progress)
        n_probe = cfg.train.probe_frames
        self.probes = (PlanProbes({a: self.storages[a] for a in cfg.abilities}, n_probe, self.seed)
                       if n_probe and not self.strategy.joint else None)
        self.state: dict[str, Any] = {"task": 0, "phase": "train", "stages": [], "sr": [], "ds": [],
                                      "train": [], "fks": [], "anchors": [], "probes": [],
                                      "probe_state": None}

    # --- checkpoints ---------------------------------------------------------------------------
    def _save(self, trainer_payload: dict[str, Any]) -> None:
        save_checkpoint(self.out / CHECKPOINT_FILE,
                        {**trainer_payload, "study": self.state, "strategy": self.strategy_name,
                         "seed": self.seed, "config": self.cfg.to_dict(), "config_name": self.cfg.name},
                        config_hash=self.hash)

    def save(self) -> None:
        """Checkpoint between tasks (every rank calls it; rank 0 writes, the others wait)."""
        if self.probes is not None:
            self.state["probe_state"] = self.probes.state_dict()
        trainer = self.trainer.state_dict()
        if self.world.main:
            self._save({"trainer": trainer, "task_progress": None})
        self.world.barrier()

    def restore(self) -> dict | None:
        ckpt = load_checkpoint(self.out / CHECKPOINT_FILE, config_hash=self.hash)
        self.trainer.load_state_dict(ckpt["trainer"])
        self.state = {"probes": [], "probe_state": None, **ckpt["study"]}
        if self.probes is not None and self.state["probe_state"] is not None:
            self.probes.load_state_dict(self.state["probe_state"])
        return ckpt.get("task_progress")

    # --- the protocol --------------------------------------------------------------------------
    def tasks(self) -> list[tuple[str, Any]]:
        if self.strategy.joint:
            return [("joint", ConcatFrames([self.storages[a] for a in self.cfg.abilities]))]
        return [(a, self.storages[a]) for a in self.cfg.abilities]

    def run(self, task_progress: dict | None) -> dict | None:
        """Train and evaluate the remaining tasks; the results (on rank 0; None on the others,
        which skip the evaluations, artifacts and probes: their state is never written)."""
        main = self.world.main
        tasks = self.tasks()
        for i, (ability, data) in enumerate(tasks):
            if i < self.state["task"]:
                continue
            if self.state["phase"] == "train":
                resume = task_progress if task_progress and task_progress["index"] == i else None
                history = [a for a, _ in tasks[:i]]
                stream = {a: self.dagger.aggregate(a, d) if self.dagger else d for a, d in tasks[:i]}
                parts = {a: self.storages[a] for a in self.cfg.abilities} if self.strategy.joint else None
                stats = self.trainer.train_task(i, ability, data, history, stream=stream, resume=resume,
                                                parts=parts)
                self.state["train"].append(stats)
                if main:
                    self._artifacts(i, ability, data)
                    if self.probes is not None:
                        self.state["probes"].append(self.probes.after_task(self.model, ability))
                self.state["phase"] = "eval"
                self.save()
            if main:
                self._evaluate(i, ability)
            self.state.update(task=i + 1, phase="train")
            self.save()
        return self.results() if main else None

    def _artifacts(self, i: int, ability: str, data) -> None:
        if not isinstance(self.model, DeLLModel):
            return
        n = self.cfg.train.fks_samples_per_task
        if n:
            g = torch.Generator().manual_seed(self.seed * 7919 + i)
            rows = sample_rows(len(data), n, g)
            # tensors, not numpy arrays: the state goes into the checkpoint (weights_only)
            feats = fused_features(self.model, data, rows).flatten(1).float().detach()
            tasks = read_key(data, rows, keys.TASK).reshape(-1).tolist()
            abil = torch.tensor([self.cfg.abilities.index(keys.ABILITIES[t]) if keys.ABILITIES[t] in
                                 self.cfg.abilities else -1 for t in tasks], dtype=torch.int64)
            self.state["fks"].append({"features": feats, "ability": abil,
                                      "stage": torch.full((len(rows),), i, dtype=torch.int64)})
        means = self.model.trajectory_space.anchors()["means"]
        self.state["anchors"].append(means.reshape(-1, keys.NUM_WAYPOINTS, 2).cpu().clone())

    def _evaluate(self, i: int, ability: str) -> None:
        ev = self.cfg.eval
        policy = self.strategy.eval_policy(self.model.driving_copy())
        result = evaluate(policy, list(self.cfg.abilities), ev.routes_per_ability, seed=ev.seed,
                          workers=ev.workers, env_config=self.cfg.data.env, progress=self.progress,
                          backend=ev.backend, device=self.trainer.device)
        write_json_atomic(self.out / "eval" / f"stage_{i}.json", result.to_dict())
        s = result.summary
        train = self.state["train"][i]
        stage = {
            "after_task": ability, "index": i,
            **{k: s[k] for k in ("driving_score", "success_rate", "multi_ability_success_rate",
                                 "route_completion", "ability_success_rate", "ability_driving_score",
                                 "num_routes", "infraction_counts")},
            "knowledge_spaces": train["knowledge_spaces"],
            "train": {"frames_seen": train["frames_seen"], "wall_time_s": train["wall_time_s"],
                      "trainable_params": train.get("trainable_params")},
            "probes": self.state["probes"][i] if i < len(self.state["probes"]) else None,
            "eval_wall_time_s": result.config["wall_time"],
        }
        self.state["stages"].append(stage)
        self.state["sr"].append([s["ability_success_rate"][a] for a in self.cfg.abilities])
        self.state["ds"].append([s["ability_driving_score"][a] for a in self.cfg.abilities])
        logger.info("after %s: SR %.1f DS %.1f", ability, s["success_rate"], s["driving_score"])

    # --- results -------------------------------------------------------------------------------
    def results(self) -> dict:
        st = self.state
        metrics: dict[str, Any] = {k: None for k in ("FR", "PFR", "FT", "BT")}
        if not self.strategy.joint:
            metrics.update(lifelong_metrics(st["sr"]))
        metrics.update(summary(st["stages"]))
        reference = sum(
            sum(s.epochs for s in protocol_stages(i, self.cfg.train)) * len(self.storages[a])
            for i, a in enumerate(self.cfg.abilities)
        )
        frames_seen = sum(t["frames_seen"] for t in st["train"])
        train_wall = sum(t["wall_time_s"] for t in st["train"])
        eval_wall = sum(s["eval_wall_time_s"] for s in st["stages"])
        extra = self.strategy.cost()
        cost = {
            "frames_seen": frames_seen,
            "task_frames": sum(len(self.storages[a]) for a in self.cfg.abilities),
            "extra_frames": int(extra.get("extra_frames", 0)),
            "data_ratio": frames_seen / max(reference, 1),
            "train_wall_time_s": train_wall,
            "eval_wall_time_s": eval_wall,
            "wall_time_s": train_wall + eval_wall,
            "extra_memory_bytes": int(extra.get("extra_memory_bytes", 0)) + _memory_bytes(self.model),
            "params": sum(p.numel() for p in self.model.parameters()),
            "dagger_frames": self.dagger.frames if self.dagger else 0,
            "strategy": {k: v for k, v in extra.items() if k not in ("extra_frames", "extra_memory_bytes")},
        }
        artifacts = {"fks_samples": None, "trajectory_anchors": None}
        if st["fks"]:
            arrays = {k: torch.cat([f[k] for f in st["fks"]]).numpy() for k in ("features", "ability", "stage")}
            _write_npz(self.out / "fks_samples.npz", arrays)
            artifacts["fks_samples"] = "fks_samples.npz"
        if st["anchors"]:
            _write_npz(self.out / "trajectory_anchors.npz",
                       {f"stage_{i}": a.numpy() for i, a in enumerate(st["anchors"])})
            artifacts["trajectory_anchors"] = "trajectory_anchors.npz"
        return {
            "strategy": self.strategy_name,
            "config_name": self.cfg.name,
            "config": self.cfg.to_dict(),
            "seed": self.seed,
            "versions": versions(),
            "abilities": list(self.cfg.abilities),
            "sr_matrix": st["sr"],
            "ds_matrix": st["ds"],
            "stages": st["stages"],
            "metrics": metrics,
            "cost": cost,
            "artifacts": artifacts,
            "dagger": None if self.dagger is None else {
                "config": self.cfg.dagger.to_dict(), "rounds": self.dagger.records},
        }


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def recorded_run(run_dir: str | Path) -> dict[str, Any]:
    """What the run in ``run_dir`` is a run of, read from its checkpoint: ``{"config"`` (the
    :class:`StudyConfig` it was written with, ``--set`` overrides and ``--dagger`` included),
    ``"strategy"``, ``"seed"``, ``"finished"}``.

    Raises:
        CheckpointError: no ``checkpoint.pt`` (the message says what the directory holds and
            how to start the run), an unreadable one, or the checkpoint of a ``dell task`` run.

    Example:
        >>> from dell_rl.study.protocol import recorded_run
        >>> run = recorded_run("runs/tiny/dell/seed_0")  # doctest: +SKIP
        >>> run["strategy"], run["seed"], run["config"].name  # doctest: +SKIP
        ('dell', 0, 'tiny')
    """
    out = Path(run_dir)
    ckpt_path = out / CHECKPOINT_FILE
    start = ("start it with `dell lifelong --config NAME --strategy S --seed N --out "
             f"{out}`")
    if not ckpt_path.exists():
        if not out.is_dir():
            raise CheckpointError(f"no run directory {out}: give the RUN_DIR of a `dell lifelong` run")
        if (out / RESULTS_FILE).exists():
            raise CheckpointError(f"{out} has results but no checkpoint to check them against")
        raise CheckpointError(
            f"{out} holds no {CHECKPOINT_FILE}: the run did not finish its first epoch, or this "
            f"is not a run directory, so it records no config, strategy or seed; {start}"
        )
    ckpt = load_checkpoint(ckpt_path)
    missing = [k for k in ("config", "strategy", "seed") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{ckpt_path} records no {', '.join(missing)}; {start}")
    if "study" not in ckpt:
        raise CheckpointError(
            f"{ckpt_path} is the checkpoint of a single-task run (`dell task`), not of a "
            "`dell lifelong` run; rerun that `dell task` command instead"
        )
    try:
        cfg = StudyConfig.from_dict(ckpt["config"], name=ckpt.get("config_name") or "run")
    except ValueError as err:
        raise CheckpointError(f"{ckpt_path} records a config this dell-rl refuses ({err})") from None
    strategy = make_strategy(ckpt["strategy"], cfg.strategy_config(ckpt["strategy"]))
    tasks = 1 if strategy.joint else len(cfg.abilities)
    return {"config": cfg, "strategy": str(ckpt["strategy"]), "seed": int(ckpt["seed"]),
            "finished": int(ckpt["study"].get("task", 0)) >= tasks and (out / RESULTS_FILE).exists()}


def write_run_report(out_dir: str | Path, results: dict | None = None) -> Path:
    """``RUN_DIR/report.md`` and ``RUN_DIR/plots/`` of one finished run (from its
    ``results.json``); returns the report's path."""
    out = Path(out_dir)
    r = results or json.loads((out / RESULTS_FILE).read_text())
    title = f"dell-rl lifelong run: {r['strategy']}, seed {r['seed']} ({r.get('config_name', '?')} config)"
    return write_report([out], out, title=title, machine=machine_description())


def run_lifelong(config: StudyConfig | str | Path, strategy: str, seed: int, out_dir: str | Path, *,
                 resume: bool = False, progress: bool = True, report: bool = True) -> dict:
    """Run (or resume) one lifelong study run; returns the results also written to
    ``out_dir/results.json``.

    Args:
        config: a :class:`StudyConfig`, a config name (``"tiny"``) or a YAML path.
        strategy: a registered strategy name (:func:`dell_rl.lifelong.available_strategies`).
        seed: the run's seed (model init, batch order, refit subsamples, strategy draws).
        out_dir: the run directory.
        resume: continue from ``out_dir/checkpoint.pt`` (a finished run returns its results).
        progress: progress bars.
        report: end with the run's own ``report.md`` and ``plots/`` (:func:`write_run_report`;
            written again when a finished run is resumed). ``dell benchmark`` passes False:
            it writes one report over all its runs.

    Raises:
        ValueError: unknown strategy, config errors.
        StorageError: a missing or mismatched task storage (the message says how to collect it).
        CheckpointError: ``resume`` without a usable checkpoint, a checkpoint of another config,
            or an existing run directory without ``resume``.
        DirectoryBusyError: another process is writing ``out_dir``.
    """
    cfg = config if isinstance(config, StudyConfig) else load_config(config)
    out = Path(out_dir)
    rank_batch_size(cfg.train, World.from_env())  # torchrun: a batch the ranks cannot share fails before any write
    world = current_world(cfg.train.device)
    with directory_lock(out) if world.main else nullcontext(out):
        results = _run_lifelong_locked(cfg, strategy, seed, out, resume, progress, report, world)
    return world.broadcast(results)


def _run_lifelong_locked(cfg: StudyConfig, strategy: str, seed: int, out: Path, resume: bool,
                         progress: bool, report: bool, world: World) -> dict | None:
    done = out / RESULTS_FILE
    ckpt = out / CHECKPOINT_FILE
    if not resume and (done.exists() or ckpt.exists()):
        raise CheckpointError(
            f"{out} already holds a run; pass resume=True (--resume) to continue it, or choose "
            "another output directory"
        )
    world.barrier()  # every rank has looked at the directory before rank 0 writes to it
    run = _Run(cfg, strategy, seed, out, progress, world)
    task_progress = None
    if resume and ckpt.exists():
        task_progress = run.restore()
        if done.exists() and run.state["task"] >= len(run.tasks()):
            results = json.loads(done.read_text())
            if report and world.main:
                write_run_report(out, results)
            return results
    elif resume and done.exists():
        raise CheckpointError(f"{out} has results but no checkpoint to check them against")
    if world.main:
        out.mkdir(parents=True, exist_ok=True)
    results = run.run(task_progress)
    if world.main:
        write_json_atomic(done, results)
        if report:
            write_run_report(out, results)
    return results
