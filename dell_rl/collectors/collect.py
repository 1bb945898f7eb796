"""Expert rollouts into task storages with TorchRL collectors.

:func:`collect_task` drives the in-env expert (:class:`ExpertPolicy`: ``action <- expert/action``)
on training routes and commits **whole episodes** into the task storage ``<out_dir>/<ability>/``
(:class:`~dell_rl.data.storage.TaskStorage`) after every batch; partial episodes at the end of a
run are dropped. ``resume=True`` continues a storage from its last committed episode on routes
no earlier round used, so a killed collection is completed without a duplicated episode.

How it runs: each worker steps ``envs_per_worker`` sub-envs in lockstep, one batched TorchRL
step for all of them (:class:`~dell_rl.collectors.env_factory.EnvFactory`); one worker is a
``torchrl.collectors.Collector`` in this process, several are a ``MultiAsyncCollector`` of
``spawn`` workers with one BLAS/OpenMP thread each (not forked from the evaluation's
forkserver: :mod:`dell_rl.evaluation.workers` says why). The main process cuts each batch into
episodes and hands the finished ones to a writer thread, which appends them to the storage
while the collector keeps stepping (the memmap writes release the GIL).

Routes: collection seed ``seed`` owns route indices ``[seed * 2**20, (seed + 1) * 2**20)`` of
:func:`dell_rl.envs.seeds.train_seeds`; with ``W`` workers of ``N`` sub-envs, sub-env ``i`` of
worker ``w`` drives indices ``first + w*N + i + k*W*N``. The stored ``episode`` key is the route
index. :func:`collect_task` commits finished episodes in route order, whatever order the
workers finish them in: an episode waits until every route before it is committed, and the
round ends at the first route where the storage holds ``frames``. So an expert storage is a
deterministic function of (ability, frames, seed, env config), the same for any number of
workers, sub-envs or machines. The price is the routes driven past the cut: 1.53 env steps per
stored frame against 1.15 in finish order (EmgBrake, 10K frames, 2 workers × 8 sub-envs; Merge
1.92 against 1.26). DAgger rounds, which run inside every training run, commit in finish order
(``in_route_order=False``); their workers step in lockstep (a synchronous collector: each batch
holds every worker's steps, in worker order), so the order in which episodes finish, and the
round, does not depend on which worker ran faster (on the ``ray`` backend it still does). They
may also keep their unfinished episodes (``keep_unfinished``): the round counts the
frames of the episodes still running and, once it holds its frames, commits those cut at their
last frame, so it ends at its frame target (to a batch) and throws no env step away; otherwise
the running episodes are dropped, the learner's longest first (19-32 % of the env steps of the
``cpu`` config's rounds). With one worker the round is a function of its inputs on either
backend: a local worker drives in this process on one torch thread, as a Ray actor or spawned
worker does, so a learner's float rounding does not depend on the trainer's ``train.threads``.

Sizes: :data:`PAPER_FRAMES` are the paper's per-task frame counts (§4.1); :func:`task_frames`
scales them by one factor.

Example:
    >>> import tempfile
    >>> from dell_rl.collectors import collect_task
    >>> st = collect_task("Merge", 200, tempfile.mkdtemp(), workers=1, progress=False,
    ...                   env_config={"observation": {"bev_size": 16, "max_objects": 4}})  # doctest: +SKIP
    >>> len(st) >= 200, st.meta["complete"]  # doctest: +SKIP
    (True, True)
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tqdm.auto import tqdm

from dell_rl.cluster import check_backend, ray_session
from dell_rl.collectors.env_factory import EnvFactory, config_hash
from dell_rl.collectors.perturbation import Perturbation, PerturbedExpert
from dell_rl.data import keys
from dell_rl.data.keys import ABILITIES
from dell_rl.data.storage import StorageError, TaskStorage, read_meta
from dell_rl.envs.seeds import train_seeds
from dell_rl.evaluation.workers import one_torch_thread, single_threaded_children

__all__ = [
    "ExpertPolicy",
    "PAPER_FRAMES",
    "ROUTES_PER_SEED",
    "STORED_KEYS",
    "collect_all",
    "collect_task",
    "default_envs_per_worker",
    "expert_policy",
    "task_frames",
]

logger = logging.getLogger(__name__)

#: frames per task in the paper (§4.1), lifelong order
PAPER_FRAMES: dict[str, int] = {
    "EmgBrake": 184_000,
    "TSign": 146_000,
    "Merge": 92_000,
    "Overtake": 78_000,
    "GiveWay": 11_000,
}
#: training route indices owned by one collection seed
ROUTES_PER_SEED = 1 << 20
#: room past the requested frames so that the episode crossing the target fits
DEFAULT_HEADROOM = 4096
#: most sub-envs one worker steps in lockstep (:func:`default_envs_per_worker`)
MAX_ENVS_PER_WORKER = 8
#: fewest frames each sub-env should drive in a round (:func:`default_envs_per_worker`)
MIN_FRAMES_PER_ENV = 600

#: keys of a collector batch that go into the storage (``source`` and ``round`` are added)
STORED_KEYS = (
    "obs", "expert", "aux", keys.TASK, keys.EPISODE, keys.STEP, keys.ACTION,
    ("next", "reward"), ("next", "done"), ("next", "terminated"), ("next", "truncated"),
)
SOURCE_EXPERT, SOURCE_DAGGER = 0, 1
_NEXT_OUTCOME = ("next", keys.OUTCOME)


def task_frames(ability: str, scale: float = 1.0) -> int:
    """Frames of ``ability`` at ``scale`` times the paper's size (at least 1).

    Example:
        >>> task_frames("GiveWay", 0.01), task_frames("EmgBrake", 0.01)
        (110, 1840)
    """
    keys.task_id(ability)
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    return max(1, round(PAPER_FRAMES[ability] * scale))


class ExpertPolicy(torch.nn.Module):
    """Copies the in-env expert's action: wrap with :func:`expert_policy` for the keys."""

    def forward(self, expert_action: torch.Tensor) -> torch.Tensor:
        return expert_action.clone()


def expert_policy() -> TensorDictModule:
    """``TensorDictModule`` reading ``expert/action`` and writing ``action`` (picklable).

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("expert", "action"): torch.tensor([1.0, 0.1])})
        >>> expert_policy()(td)["action"].tolist()
        [1.0, 0.10000000149011612]
    """
    return TensorDictModule(ExpertPolicy(), in_keys=[keys.EXPERT_ACTION], out_keys=[keys.ACTION])


def _make_collector(factories: Sequence[EnvFactory], policy, steps_per_worker: int, seed: int,
                    backend: str = "local", lockstep: bool = False):
    """A ``Collector`` (one worker, this process) or a ``MultiAsyncCollector`` of spawn workers
    (``MultiSyncCollector`` with ``lockstep``); with ``backend="ray"``, a ``RayCollector`` of one
    remote ``Collector`` per factory (Ray must be connected: :func:`dell_rl.cluster.ray_session`).

    Each worker steps its factory's ``envs`` sub-envs ``ceil(steps_per_worker / envs)`` times
    per batch and starts its next batch as soon as the main process has taken the last one (the
    synchronous ``MultiSyncCollector`` holds every worker until the slowest is done and the
    main process has stacked their batches: 849 against 928 env steps/s with 2 workers of 8
    sub-envs on 2 cores, Merge, 12000 frames, in a one-off comparison script). ``lockstep``
    takes that price for a batch that holds every worker's steps, rows in worker order
    (``[workers · envs, T]``), so that the order in which episodes finish, and with it a round
    that commits in finish order, does not depend on which worker ran faster.
    The single-process collector returns its own buffer (``return_same_td``): the caller copies
    what it keeps before asking for the next batch.

    Returns ``(collector, schemes)``: the weight-sync schemes handed to a multi-process
    collector (none for one worker). Stop both with :func:`_shutdown_collector`.
    """
    from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
    from torchrl.weight_update import SharedMemWeightSyncScheme

    envs = factories[0].envs
    frames = -(-steps_per_worker // envs) * envs  # whole lockstep steps of every sub-env
    common = dict(total_frames=-1, auto_register_policy_transforms=False)
    schemes = []
    if backend == "ray":
        from torchrl.collectors.distributed import RayCollector

        collector = RayCollector(
            list(factories), policy, collector_class=Collector, frames_per_batch=frames,
            num_collectors=len(factories), remote_configs={"num_cpus": 1}, sync=False,
            # torchrl 0.15's RayCollector iterates while collected < total_frames: -1 (endless
            # for the other collectors) would yield nothing; the round stops it itself
            total_frames=2**62, collector_kwargs={"auto_register_policy_transforms": False},
        )
        # no update_policy_weights_: each remote Collector unpickles the policy with its weights
        # (tests/test_cluster.py: a learner's Ray round writes the local round's frames), while
        # torchrl's Ray weight sync sends them over gloo, which refuses the channels-last
        # convolution weights ("input tensor has to be contiguous")
    elif len(factories) == 1:
        collector = Collector(factories[0], policy, frames_per_batch=frames, return_same_td=True, **common)
    else:
        schemes.append(SharedMemWeightSyncScheme(atomic=True))
        # the synchronous collector's batch holds every worker's steps: [workers · envs, T]
        kind, batch, extra = ((MultiSyncCollector, frames * len(factories), {"cat_results": 0}) if lockstep
                              else (MultiAsyncCollector, frames, {}))
        with single_threaded_children():
            collector = kind(list(factories), policy, frames_per_batch=batch, num_sub_threads=1,
                             weight_sync_schemes={"policy": schemes[0]}, **extra, **common)
    # no collector.set_seed: the route schedule of each env fixes every reset seed
    torch.manual_seed(seed)
    return collector, schemes


def _shutdown_collector(collector, schemes) -> None:
    """Stop the collector's workers, then its weight-sync schemes.

    ``MultiAsyncCollector.shutdown`` (torchrl 0.15) joins the workers and closes its own pipes
    and queue but leaves the schemes running: a ``SharedMemWeightSyncScheme`` keeps an
    ``mp.Queue`` of instructions per worker and only stops in ``shutdown``, which its
    ``__del__`` calls. Left to ``__del__`` at interpreter exit, its ``queue.put("stop")``
    starts the queue's feeder thread during finalisation, a thread that never runs, and
    ``Thread.start`` waits for it forever: the process never exits. Stopped here, the put,
    the feeder thread and the queues' close happen while the interpreter is alive.
    """
    try:
        collector.shutdown()
    finally:
        for scheme in schemes:
            scheme.shutdown()


class _EpisodeAssembler:
    """Cuts batches ``[sub-envs, T]`` into episodes; hands out the finished ones.

    A row is one sub-env's run of ``T`` steps: it holds the end of one episode and the start of
    the next wherever ``next/done`` is set. Episodes are keyed by their id (the route index),
    so the batches may come from any worker in any order. The chunks are views of the batch
    they came from, which must be the caller's own copy.
    """

    def __init__(self):
        self.pending: dict[int, list[TensorDictBase]] = {}
        #: episodes whose first frames never came (they are skipped, not waited for)
        self.dropped: set[int] = set()

    def add(self, batch: TensorDictBase) -> list[list[TensorDictBase]]:
        rows, steps = batch.shape
        done = batch["next", "done"].reshape(rows, steps, -1).any(-1)
        ends: dict[int, list[int]] = {}
        for r, t in done.nonzero().tolist():
            ends.setdefault(r, []).append(t)
        finished = []
        for r in range(rows):
            start = 0
            for end in [*ends.get(r, []), steps - 1]:
                if end < start:
                    continue
                part = batch[r, start:end + 1]
                start = end + 1
                episode = int(part[keys.EPISODE][0])
                chunks = self.pending.setdefault(episode, [])
                if not chunks and int(part[keys.STEP][0]) != 0:
                    logger.warning("dropping %d frames of episode %d: they do not start at step 0",
                                   part.shape[0], episode)
                    self.pending.pop(episode)
                    self.dropped.add(episode)
                    continue
                chunks.append(part)
                if bool(done[r, end]):
                    finished.append(self._check(self.pending.pop(episode)))
        return finished

    def pending_frames(self) -> int:
        """Frames of the episodes begun and not finished yet."""
        return sum(c.shape[0] for chunks in self.pending.values() for c in chunks)

    def cut(self) -> list[list[TensorDictBase]]:
        """Hand out every unfinished episode as it stands, truncated at its last frame.

        That frame's ``next/truncated`` and ``next/done`` are set (``next/terminated`` stays as
        the env left it, so false), as the env would at a time limit; the episodes are forgotten.
        """
        out = []
        for episode in list(self.pending):
            chunks = self._check(self.pending.pop(episode))
            last = chunks[-1].clone()
            last["next", "truncated"][-1] = True
            last["next", "done"][-1] = True
            out.append([*chunks[:-1], last])
        return out

    @staticmethod
    def _check(chunks: list[TensorDictBase]) -> list[TensorDictBase]:
        steps = torch.cat([c[keys.STEP] for c in chunks])
        episodes = torch.cat([c[keys.EPISODE] for c in chunks])
        if not torch.equal(steps, torch.arange(len(steps))) or not (episodes == episodes[0]).all():
            raise RuntimeError(f"episode {int(episodes[0])} has non-consecutive steps; collector bug")
        return chunks


class _Committer:
    """Appends finished episodes to the task storage on a background thread.

    The memmap writes release the GIL, so the collector keeps stepping while a batch is
    written. :meth:`TaskStorage.append` runs one call at a time, in order, so the commit
    protocol (rows first, then ``meta.json``) is the same as on the main thread. At most
    ``depth`` appends wait in the queue; an error in the thread is raised on the next
    :meth:`put` or in :meth:`close`.
    """

    def __init__(self, st: TaskStorage, bar, depth: int = 2):
        self.st, self.bar = st, bar
        self.error: BaseException | None = None
        self.queue: queue.Queue = queue.Queue(maxsize=depth)
        self.thread = threading.Thread(target=self._run, name="dell-commit", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while (item := self.queue.get()) is not None:
            if self.error is not None:
                continue
            chunks, episodes = item
            try:
                self.st.append(chunks, episodes)
                self.bar.update(sum(n for _, _, n in episodes))
                self.bar.set_postfix(episodes=self.st.meta["episodes"], refresh=False)
            except BaseException as err:  # noqa: BLE001  (handed to the main thread)
                self.error = err

    def put(self, chunks: list[TensorDictBase], episodes: list[tuple[int, int, int]]) -> None:
        if self.error is not None:
            raise self.error
        self.queue.put((chunks, episodes))

    def close(self, raise_error: bool = True) -> None:
        """Finish the queued appends and stop the thread."""
        self.queue.put(None)
        self.thread.join()
        if raise_error and self.error is not None:
            raise self.error


def collect_task(
    ability: str,
    frames: int,
    out_dir: str | Path,
    workers: int = 1,
    seed: int = 0,
    resume: bool = False,
    *,
    env_config: Mapping | None = None,
    progress: bool = True,
    steps_per_batch: int = 200,
    envs_per_worker: int | None = None,
    headroom: int = DEFAULT_HEADROOM,
    perturbation: Perturbation | Mapping | None = None,
    backend: str = "local",
) -> TaskStorage:
    """Collect at least ``frames`` expert frames of ``ability`` into ``<out_dir>/<ability>/``.

    Args:
        ability: one of :data:`~dell_rl.data.keys.ABILITIES`.
        frames: frames the task storage holds when done (the last episode may overshoot).
        out_dir: the dataset directory; the task storage is its ``<ability>`` sub-directory.
        workers: collector processes; 1 collects in this process.
        seed: collection seed in ``[0, 64)``: selects the block of training routes.
        resume: continue an existing storage (same env config) instead of refusing it.
        env_config: env config dict (the storage records it and its hash).
        progress: show a progress bar with frames/s.
        steps_per_batch: env steps per worker between two commits.
        envs_per_worker: sub-envs each worker steps in lockstep (one batched TorchRL step
            serves them all); default :func:`default_envs_per_worker` of ``frames`` and ``workers``.
        headroom: storage room past ``frames`` for the episode that crosses it.
        perturbation: steering bursts on the executed expert action
            (:class:`~dell_rl.collectors.perturbation.Perturbation`, or its mapping); the storage
            records it and a resume must use the same.
        backend: ``"local"`` (this machine's processes) or ``"ray"`` (``workers`` Ray actors on
            the cluster :func:`dell_rl.cluster.ray_session` connects to); the same storage.

    Returns:
        the opened :class:`~dell_rl.data.storage.TaskStorage`.
    """
    keys.task_id(ability)
    backend = check_backend(backend)
    for name, value, low in (("frames", frames, 1), ("workers", workers, 1),
                             ("steps_per_batch", steps_per_batch, 1), ("headroom", headroom, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if not 0 <= seed < 64:
        raise ValueError(f"seed must lie in [0, 64), got {seed}")
    env_config = dict(env_config or {})
    chash = config_hash(env_config)
    if not isinstance(perturbation, Perturbation):
        perturbation = Perturbation.from_dict(perturbation)
    root = Path(out_dir) / ability
    st = _open_or_create(root, ability, frames, headroom, env_config, chash, seed, resume)
    recorded = st.meta.get("perturbation")
    if st.meta["rounds"] and not perturbation.matches(recorded):
        raise StorageError(
            f"{root} was collected with perturbation {recorded}, now {perturbation.to_dict()}; "
            "resume with the same data.perturbation or collect into a new directory"
        )
    if recorded is None:
        st.update_meta(perturbation=perturbation.to_dict())
    if len(st) >= frames:
        logger.info("%s already holds %d >= %d frames", root, len(st), frames)
        if not st.meta["complete"]:
            st.update_meta(complete=True)
        return st

    if perturbation.active:
        policy, source = PerturbedExpert(perturbation), "expert (perturbed)"
    else:
        policy, source = expert_policy(), "expert"
    return _run_round(st, ability, frames, policy, source, workers, seed, env_config, progress,
                      steps_per_batch, envs_per_worker, backend)


def default_envs_per_worker(frames: int, workers: int) -> int:
    """Default sub-envs per worker: :data:`MAX_ENVS_PER_WORKER`, fewer for a small collection.

    The partial episodes still running when the target is reached are dropped, about half an
    episode per sub-env, so each sub-env should drive at least
    :data:`MIN_FRAMES_PER_ENV` frames (a few episodes).

    Example:
        >>> default_envs_per_worker(100_000, 2), default_envs_per_worker(3000, 1), default_envs_per_worker(200, 1)
        (8, 5, 1)
    """
    return max(1, min(MAX_ENVS_PER_WORKER, frames // (workers * MIN_FRAMES_PER_ENV)))


def _run_round(st: TaskStorage, ability: str, frames: int, policy, source: str, workers: int,
               seed: int, env_config: dict, progress: bool, steps_per_batch: int,
               envs: int | None = None, backend: str = "local",
               in_route_order: bool = True, keep_unfinished: bool = False) -> TaskStorage:
    """One collection round into ``st`` until it holds ``frames`` frames.

    The policy writes ``action`` (and may write ``source``: 0 = the expert drove, 1 = the
    learner); whole episodes are committed, tagged with the round number. The round's record
    in ``meta["rounds"]`` counts its episodes, their successes (closed-loop, from the env's
    ``outcome``) and the frames the learner drove, and its speed: ``frames_per_s`` (committed
    frames over the whole wall time), ``startup_s`` (until the first batch: process spawn, env
    construction, the first ``steps_per_batch`` steps) and ``steady_env_steps_per_s`` (env
    steps after the first batch over the time after it). ``in_route_order`` commits the
    episodes in route order (module docstring), else as they finish. ``keep_unfinished`` (finish
    order only) counts the frames of the episodes still running toward ``frames`` and, once the
    round holds enough, commits those episodes cut at their last frame (``next/truncated``)
    instead of discarding them; the record counts them as ``cut_episodes``, outside
    ``episodes`` and ``success_rate``.
    """
    if keep_unfinished and in_route_order:
        raise ValueError("keep_unfinished needs in_route_order=False: a cut episode has no place in route order")
    envs = default_envs_per_worker(frames - len(st), workers) if envs is None else envs
    if isinstance(envs, bool) or not isinstance(envs, int) or envs < 1:
        raise ValueError(f"envs_per_worker must be an integer >= 1, got {envs!r}")
    round_id = len(st.meta["rounds"])
    first_route = st.meta["next_route"]
    factories = [EnvFactory(ability, env_config, first_route + w * envs, workers * envs, envs)
                 for w in range(workers)]
    rounds = st.meta["rounds"] + [{
        "round": round_id, "source": source, "backend": backend, "workers": workers,
        "envs_per_worker": envs, "in_route_order": in_route_order, "keep_unfinished": keep_unfinished,
        "seed": seed, "first_route": first_route, "frames_before": len(st), "started": time.time(),
        "finished": None,
    }]
    st.update_meta(rounds=rounds, target_frames=frames, complete=False)
    # one local worker drives in this process, on one torch thread like every worker process
    where = (ray_session() if backend == "ray" else
             one_torch_thread() if len(factories) == 1 else contextlib.nullcontext())
    with where:
        return _drive_round(st, ability, frames, policy, factories, steps_per_batch, seed, backend,
                            progress, source, round_id, first_route, in_route_order, keep_unfinished)


def _drive_round(st, ability, frames, policy, factories, steps_per_batch, seed, backend, progress,
                 source, round_id, first_route, in_route_order, keep_unfinished) -> TaskStorage:
    """The collector loop of :func:`_run_round`: ordered commits, then the round's record."""
    bar = tqdm(total=frames, initial=len(st), desc=f"collect {ability} ({source})", unit="frame",
               disable=not progress, dynamic_ncols=True)
    assembler = _EpisodeAssembler()
    t0, frames0, env_steps = time.perf_counter(), len(st), 0
    committed, capacity = len(st), st.meta["capacity"]  # frames handed to the committer
    episodes, successes, learner_frames, cut_episodes = 0, 0, 0, 0
    first_batch = None  # (time, env steps) when the first batch arrived: the end of the startup
    ready: dict[int, list[TensorDictBase]] = {}  # finished episodes waiting for an earlier route
    next_episode = first_route  # the route the storage commits next
    collector, schemes = _make_collector(factories, policy, steps_per_batch, seed, backend,
                                         lockstep=not in_route_order)
    committer = _Committer(st, bar)
    failed = True
    try:
        for batch in collector:
            env_steps += batch.numel()
            if first_batch is None:
                first_batch = (time.perf_counter(), env_steps)
            stored = STORED_KEYS + ((keys.SOURCE,) if keys.SOURCE in batch.keys() else ())
            for parts in assembler.add(batch.select(*stored, _NEXT_OUTCOME, strict=True).clone()):
                ready[int(parts[0][keys.EPISODE][0])] = parts
            chunks, eps = [], []
            # enough frames in hand, finished or not: the running episodes end here
            cut = (assembler.cut() if keep_unfinished and committed + _frames_of(ready.values())
                   + assembler.pending_frames() >= frames else [])
            while committed < frames or cut:
                finished = True
                if in_route_order:
                    while next_episode in assembler.dropped:
                        next_episode += 1
                    parts = ready.pop(next_episode, None)
                    next_episode += parts is not None
                elif ready:
                    parts = ready.pop(next(iter(ready)))
                else:
                    parts, finished = (cut.pop(), False) if cut else (None, True)
                if parts is None:
                    break
                n = sum(p.shape[0] for p in parts)
                if committed + n > capacity:
                    logger.warning("an episode of %d frames does not fit the storage; stopping", n)
                    frames = committed  # done: no room left
                    break
                ep = int(parts[0][keys.EPISODE][0])
                successes += int(parts[-1][_NEXT_OUTCOME][-1] == 1)
                for part in parts:
                    part = part.exclude(_NEXT_OUTCOME)
                    if keys.SOURCE not in part.keys():
                        part[keys.SOURCE] = torch.full((part.shape[0],), SOURCE_EXPERT, dtype=torch.int64)
                    part[keys.ROUND] = torch.full((part.shape[0],), round_id, dtype=torch.int64)
                    learner_frames += int((part[keys.SOURCE] == SOURCE_DAGGER).sum())
                    chunks.append(part)
                eps.append((ep, train_seeds(ability, 1, start=ep)[0], n))
                committed += n
                episodes += finished
                cut_episodes += not finished
            if chunks:
                committer.put(chunks, eps)
            if committed >= frames:
                break
        failed = False
    finally:
        _shutdown_collector(collector, schemes)
        committer.close(raise_error=not failed)
        bar.close()
    t_end = time.perf_counter()
    wall = t_end - t0
    rounds = st.meta["rounds"]
    startup = (first_batch[0] - t0) if first_batch else wall
    steady = ((env_steps - first_batch[1]) / (t_end - first_batch[0])
              if first_batch and t_end > first_batch[0] and env_steps > first_batch[1] else None)
    rounds[-1].update(finished=time.time(), wall_time=wall, frames=len(st) - frames0,
                      env_steps=env_steps, frames_per_s=(len(st) - frames0) / max(wall, 1e-9),
                      startup_s=startup, steady_env_steps_per_s=steady,
                      episodes=episodes, successes=successes,
                      success_rate=100.0 * successes / episodes if episodes else None,
                      learner_frames=learner_frames, cut_episodes=cut_episodes)
    st.update_meta(rounds=rounds, complete=len(st) >= frames)
    return st


def _frames_of(episodes) -> int:
    return sum(p.shape[0] for parts in episodes for p in parts)


def _open_or_create(root: Path, ability: str, frames: int, headroom: int, env_config: dict,
                    chash: str, seed: int, resume: bool) -> TaskStorage:
    if (root / "meta.json").exists():
        if not resume:
            try:
                committed = read_meta(root)["frames"]
            except StorageError:
                committed = None
            if committed != 0:
                raise StorageError(
                    f"{root} already holds a task storage; pass resume=True (--resume) to continue "
                    "it, or delete it / choose another output directory"
                )
        else:
            st = TaskStorage.open(root)
            if st.meta["ability"] != ability:
                raise StorageError(f"{root} holds {st.meta['ability']}, not {ability}")
            if st.meta["config_hash"] != chash:
                raise StorageError(
                    f"{root} was collected with another env config (hash {st.meta['config_hash']}, "
                    f"now {chash}); resume with the same config or collect into a new directory"
                )
            if frames > st.meta["capacity"]:
                raise StorageError(
                    f"{root} has room for {st.meta['capacity']} frames, {frames} requested; "
                    "collect the larger task into a new directory"
                )
            if st.meta["frames"] > 0 or st.meta["rounds"]:
                return st
    st = TaskStorage.create(root, ability, frames + headroom, env_config=env_config,
                            config_hash=chash, target_frames=frames, overwrite=resume)
    st.update_meta(next_route=seed * ROUTES_PER_SEED)
    return st


def collect_all(
    out_dir: str | Path,
    scale: float = 1.0,
    workers: int = 1,
    seed: int = 0,
    resume: bool = False,
    abilities: Sequence[str] | None = None,
    **kwargs,
) -> dict[str, TaskStorage]:
    """:func:`collect_task` for every ability (lifelong order) at ``scale`` × the paper's sizes."""
    out = {}
    for ability in abilities or ABILITIES:
        out[ability] = collect_task(ability, task_frames(ability, scale), out_dir, workers, seed,
                                    resume, **kwargs)
    return out

