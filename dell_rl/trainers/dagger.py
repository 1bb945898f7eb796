"""DAgger-style closed-loop refinement inside the lifelong trainer (the ``dagger:`` section).

After chosen epochs of a task's main stage, :class:`DaggerRounds` rolls the current policy out
on the ability's *training* routes with β-mixing (the expert drives with probability β, the
learner otherwise; β decays per round), the in-env expert labels every visited state, and the
frames go into a run-local task storage ``RUN_DIR/dagger/<ability>/`` (``source`` = 1 where the
learner drove, the round number in ``round``). Training continues on the aggregate of the
expert storage and the DAgger storage; rehearsal strategies and the DPMM refits see the
aggregate too. The shared expert dataset is never written.

Each round builds a fresh collector (worker processes with ``workers > 1``) around a copy of
the current weights, so the workers always drive the policy as it is now. Routes come from a
block of training routes that no expert collection of the same data seed uses
(:data:`DAGGER_ROUTE_BLOCK` + run seed), disjoint from every evaluation route.

A round of an ability collects ``frames`` frames, or ``ability_frames[ability]`` where that
names it (:meth:`DaggerConfig.frames_for`). Joint training runs every round on each of its
abilities, that many frames each, and trains on the aggregates of all of them
(:meth:`DaggerRounds.aggregate_parts`).

Schedule: with ``rounds = R`` and ``E`` main-stage epochs, round ``r`` runs after epoch
``floor((r + 1) · E / (R + 1))`` (so every round's frames are trained on); ``R <= E - 1``.

Resume: the checkpoint keeps the record of every finished round; a resumed run drops the
rounds a storage holds beyond them (:meth:`~dell_rl.data.storage.TaskStorage.keep_rounds`), so
a redone round collects the same routes and the run ends with the same frames.

Under torchrun rank 0 alone collects and writes the rounds (the trainer hands the other ranks
its record) and rolls the storages back on resume; the other ranks read the frames once it has.

Example:
    >>> from dell_rl.trainers.dagger import DaggerConfig, round_epochs
    >>> round_epochs(DaggerConfig(enabled=True, rounds=2), epochs=3)
    [1, 2]
    >>> [round(DaggerConfig(beta=0.5, beta_decay=0.5).beta_of(r), 3) for r in range(3)]
    [0.5, 0.25, 0.125]
    >>> cfg = DaggerConfig(frames=10000, ability_frames={"GiveWay": 20000})
    >>> cfg.frames_for("GiveWay"), cfg.frames_for("Merge")
    (20000, 10000)
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from dell_rl.cluster import check_backend
from dell_rl.collectors.collect import ROUTES_PER_SEED
from dell_rl.collectors.dagger import collect_dagger
from dell_rl.collectors.env_factory import config_hash
from dell_rl.data.keys import ABILITIES
from dell_rl.data.sections import section_from_dict, section_to_dict
from dell_rl.data.storage import TaskStorage
from dell_rl.data.stream import ConcatFrames
from dell_rl.trainers.distributed import current_world

__all__ = ["DAGGER_ROUTE_BLOCK", "DaggerConfig", "DaggerRounds", "round_epochs"]

logger = logging.getLogger(__name__)

#: first collection-seed block of the DAgger routes (expert collections use seeds 0..31)
DAGGER_ROUTE_BLOCK = 32


@dataclass(frozen=True)
class DaggerConfig:
    """The ``dagger:`` section.

    Attributes:
        enabled: run DAgger rounds (``dell lifelong --dagger`` turns it on).
        rounds: rounds per task (<= main-stage epochs − 1).
        frames: expert-labelled frames per round.
        ability_frames: frames per round of the abilities it names (ability -> frames), in place
            of ``frames``.
        beta: β of the first round (probability that the expert drives).
        beta_decay: β of round r = ``beta · beta_decay**r``.
        per: mix per ``"step"`` or per ``"episode"``.
        workers: collector processes per round (Ray actors with ``backend: ray``).
        steps_per_batch: env steps per worker between two commits.
        backend: ``local`` or ``ray`` (:mod:`dell_rl.cluster`): where the rounds' collectors
            run. The learner's weights travel to the Ray actors with the collector.
        keep_unfinished: when a round has its frames, commit the episodes still running, cut
            there, instead of discarding them (:func:`~dell_rl.collectors.collect_dagger`): the
            learner's longest episodes (stuck behind a car, waiting at a line) are labelled too,
            and no env step is thrown away (the ``cpu`` config's rounds threw away 19-32 % of
            theirs). Off by default, as every ``cpu`` table ran; the ``demo`` config turns it on.
            Measured (eval seed 1, 50 routes): DeLL on the ``cpu`` config's GiveWay, seeds 1-3,
            80 / 80 / 54 % with it against 82 / 86 / 72 without; on the ``demo`` config, one seed
            per (ability, model), 74.8 % over its ten single-task runs against 66.4 (another
            commit and machine load: a picture, not a result).
    """

    enabled: bool = False
    rounds: int = 2
    frames: int = 400
    ability_frames: Mapping[str, int] = field(default_factory=dict)
    beta: float = 0.5
    beta_decay: float = 0.5
    per: str = "step"
    workers: int = 1
    steps_per_batch: int = 200
    backend: str = "local"
    keep_unfinished: bool = False

    def __post_init__(self) -> None:
        check_backend(self.backend)
        if self.rounds < 1 or self.frames < 1 or self.workers < 1 or self.steps_per_batch < 1:
            raise ValueError("dagger.rounds, frames, workers and steps_per_batch must be >= 1")
        if not isinstance(self.ability_frames, Mapping):
            raise ValueError(f"dagger.ability_frames must map abilities to frames, got {self.ability_frames!r}")
        for ability, n in self.ability_frames.items():
            if ability not in ABILITIES:
                raise ValueError(f"dagger.ability_frames names {ability!r}; abilities: {', '.join(ABILITIES)}")
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f"dagger.ability_frames.{ability} must be an int >= 1, got {n!r}")
        if not 0.0 <= self.beta <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError("dagger.beta and dagger.beta_decay must lie in [0, 1]")
        if self.per not in ("step", "episode"):
            raise ValueError(f"dagger.per must be 'step' or 'episode', got {self.per!r}")

    def frames_for(self, ability: str) -> int:
        """Frames per round of ``ability``."""
        return int(self.ability_frames.get(ability, self.frames))

    def beta_of(self, round_index: int) -> float:
        return self.beta * self.beta_decay ** int(round_index)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> DaggerConfig:
        return section_from_dict(cls, values, "dagger")

    def to_dict(self) -> dict[str, Any]:
        return section_to_dict(self)


def round_epochs(cfg: DaggerConfig, epochs: int) -> list[int]:
    """The main-stage epoch counts after which the rounds run (module docstring)."""
    if cfg.rounds > epochs - 1:
        raise ValueError(
            f"dagger.rounds={cfg.rounds} needs at least {cfg.rounds + 1} main-stage epochs "
            f"(train.epochs={epochs}) so that every round's frames are trained on"
        )
    return [((r + 1) * epochs) // (cfg.rounds + 1) for r in range(cfg.rounds)]


class DaggerRounds:
    """DAgger rounds of one run: storages under ``root``, round records, rollback on resume.

    Args:
        cfg: the ``dagger:`` section.
        root: ``RUN_DIR/dagger``.
        env_config: the study's env config (the expert storages were collected with it).
        seed: the run seed (mixing draws, route block).
    """

    def __init__(self, cfg: DaggerConfig, root: str | Path, env_config: Mapping | None,
                 seed: int = 0) -> None:
        self.cfg = cfg
        self.root = Path(root)
        self.env_config = dict(env_config or {})
        self.seed = int(seed)
        #: every finished round: ability, round, beta, frames, learner frames, success, wall time
        self.records: list[dict] = []

    # --- storages ------------------------------------------------------------------------------
    def storage(self, ability: str) -> TaskStorage:
        """The run-local DAgger storage of ``ability`` (created with room for every round)."""
        path = self.root / ability
        if (path / "meta.json").exists():
            return TaskStorage.open(path)
        capacity = self.cfg.rounds * self.cfg.frames_for(ability) + 4096
        st = TaskStorage.create(path, ability, capacity, env_config=self.env_config,
                                config_hash=config_hash(self.env_config), target_frames=0)
        block = DAGGER_ROUTE_BLOCK + self.seed % DAGGER_ROUTE_BLOCK
        st.update_meta(next_route=block * ROUTES_PER_SEED)
        return st

    def aggregate(self, ability: str, expert) -> Any:
        """The expert frames plus this run's DAgger frames of ``ability`` (the expert frames
        alone while there are none)."""
        path = self.root / ability
        if not (path / "meta.json").exists():
            return expert
        dagger = TaskStorage.open(path)
        return ConcatFrames([expert, dagger]) if len(dagger) else expert

    def aggregate_parts(self, parts: Mapping[str, Any]) -> ConcatFrames:
        """Joint training: the aggregate of every ability of ``parts`` (ability → its expert
        frames), read as one in the order of ``parts``."""
        return ConcatFrames([self.aggregate(a, frames) for a, frames in parts.items()])

    # --- one round -----------------------------------------------------------------------------
    def run_round(self, ability: str, round_index: int, policy, progress: bool = True) -> dict:
        """Collect round ``round_index`` of ``ability`` with ``policy`` as the learner."""
        if self.rounds_done(ability) != round_index:
            raise RuntimeError(f"DAgger round {round_index} of {ability} is not the next round")
        st = self.storage(ability)
        st.keep_rounds(round_index)  # drop what an interrupted attempt at this round committed
        beta = self.cfg.beta_of(round_index)
        learner = copy.deepcopy(policy)
        t0 = time.perf_counter()
        threads = torch.get_num_threads()
        try:
            st = collect_dagger(learner, ability, self.cfg.frames_for(ability), self.root, beta, per=self.cfg.per,
                                workers=self.cfg.workers, seed=self.seed, env_config=self.env_config,
                                progress=progress, steps_per_batch=self.cfg.steps_per_batch,
                                backend=self.cfg.backend, keep_unfinished=self.cfg.keep_unfinished)
        finally:
            torch.set_num_threads(threads)
        info = st.meta["rounds"][-1]
        record = {
            "ability": ability, "round": round_index, "beta": beta,
            "frames": int(info["frames"]), "learner_frames": int(info.get("learner_frames", 0)),
            "episodes": int(info.get("episodes", 0)), "success_rate": info.get("success_rate"),
            "cut_episodes": int(info.get("cut_episodes", 0)),
            "wall_time_s": time.perf_counter() - t0,
        }
        self.records.append(record)
        logger.info("DAgger %s round %d (beta %.3f): %d frames, learner drove %d, success %s, %d cut",
                    ability, round_index, beta, record["frames"], record["learner_frames"],
                    record["success_rate"], record["cut_episodes"])
        return record

    def rounds_done(self, ability: str) -> int:
        return sum(r["ability"] == ability for r in self.records)

    @property
    def frames(self) -> int:
        """Expert-labelled DAgger frames collected so far."""
        return sum(r["frames"] for r in self.records)

    # --- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"records": copy.deepcopy(self.records)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.records = copy.deepcopy(list(state["records"]))
        world = current_world()
        if world.main:  # drop rounds an interrupted run committed after this checkpoint
            for meta in self.root.glob("*/meta.json"):
                TaskStorage.open(meta.parent).keep_rounds(self.rounds_done(meta.parent.name))
        world.barrier()
