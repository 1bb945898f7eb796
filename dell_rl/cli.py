"""The ``dell`` command line.

Every subcommand is one function decorated with :func:`command`: it receives its own
``argparse`` parser, adds its arguments, and returns the function that runs it
(``run(args) -> exit code``). Adding a subcommand is adding one such function.

Commands:
    dell eval      closed-loop evaluation of a policy on the seeded evaluation routes
    dell collect   expert rollouts into per-task storages (one ability, or all five)
    dell data      inspect task storages (``dell data info DIR``), MCAP / Minari export and import, NPZ import
    dell lifelong  one lifelong run (a strategy, a seed) → RUN_DIR/results.json, report.md, plots/;
                   ``--resume RUN_DIR`` continues one with the config, strategy and seed it records
    dell benchmark strategies × seeds, resumable, one report with 95 % CIs
    dell task      one ability learned as a first task, evaluated closed loop
    dell dagger-study  DAgger vs plain imitation at equal expert-labelled frames, per ability
    dell shift-study   trained runs driven clean and under sensor confounders (or a spurious brake cue), on the same routes
    dell report    report.md and plots from run directories

Under ``torchrun --nproc_per_node N -m dell_rl.cli lifelong ...`` (or ``dell task``) every
rank runs the command and trains its shard (:mod:`dell_rl.trainers.distributed`); only rank 0
logs INFO lines and prints.

Example:
    >>> from dell_rl.cli import build_parser
    >>> args = build_parser().parse_args(["eval", "--policy", "expert", "--routes-per-ability", "2"])
    >>> args.command, args.policy, args.routes_per_ability, args.workers
    ('eval', 'expert', 2, 1)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from dell_rl.data.keys import ABILITIES
from dell_rl.data.provenance import dist_version, versions

__all__ = ["main", "build_parser", "command", "versions"]

Runner = Callable[[argparse.Namespace], int]
#: the policies dell_rl.evaluation registers itself (the `dell eval --policy` help lists them)
BUILTIN_POLICIES = ("expert", "expert_plan")
_COMMANDS: list[tuple[str, str, Callable[[argparse.ArgumentParser], Runner]]] = []


def command(name: str, help: str):
    """Register ``fn(parser) -> run`` as the subcommand ``dell <name>``."""

    def register(fn: Callable[[argparse.ArgumentParser], Runner]):
        if any(n == name for n, _, _ in _COMMANDS):
            raise ValueError(f"dell subcommand {name!r} is registered twice")
        _COMMANDS.append((name, help, fn))
        return fn

    return register


class _CommandError(Exception):
    """A user error inside a subcommand: printed as ``dell <cmd>: error: ...``, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    """The ``dell`` parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="dell", description="dell-rl: lifelong imitation learning of driving (DeLL)."
    )
    parser.add_argument("--version", action="version", version=f"dell-rl {_version('dell-rl')}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, help_text, fn in _COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(run=fn(p))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dell`` console script; returns the exit code."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv
    _log_to_stderr(quiet=not _main_rank())
    from dell_rl.data.atomic import DirectoryBusyError, DiskFullError

    try:
        if os.environ.get("WORLD_SIZE", "1") != "1" and args.command not in _TORCHRUN_COMMANDS:
            raise _CommandError(
                f"dell {args.command} does not run under torchrun (WORLD_SIZE="
                f"{os.environ['WORLD_SIZE']}): every rank would do the same work into the same files; "
                f"run it as one process. Under torchrun: dell {' or dell '.join(sorted(_TORCHRUN_COMMANDS))}"
                + ("; run `torchrun ... dell lifelong --strategy S --seed N --out DIR/S/seed_N` per run, "
                   "then `dell report DIR --out DIR`" if args.command == "benchmark" else ""))
        return int(args.run(args) or 0)
    except (_CommandError, ValueError, DiskFullError, DirectoryBusyError) as err:
        print(f"dell {args.command}: error: {err}", file=sys.stderr)
        return 2


# --- helpers ---------------------------------------------------------------------------------
_version = dist_version


#: the subcommands that train data-parallel under torchrun (dell_rl.trainers.distributed)
_TORCHRUN_COMMANDS = ("lifelong", "task")


def _main_rank() -> bool:
    """Not a torchrun rank other than 0 (``RANK``, as :class:`dell_rl.trainers.distributed.World`
    reads it; read here without importing torch)."""
    return os.environ.get("RANK", "0") == "0"


def _log_to_stderr(quiet: bool = False) -> None:
    """dell-rl's INFO lines (per-epoch losses, refits, per-task results) on stderr (``quiet``:
    warnings only, the torchrun ranks other than 0)."""
    import logging

    log = logging.getLogger("dell_rl")
    if not log.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s", "%H:%M:%S"))
        log.addHandler(handler)
        log.setLevel(logging.WARNING if quiet else logging.INFO)


def _mapping_arg(text: str | None, flag: str) -> dict | None:
    """A mapping given on the command line: a JSON object, or the path of a .json / .yaml file
    holding one (``None`` when the flag is absent)."""
    if text is None:
        return None
    path = Path(text)
    if path.suffix in (".json", ".yaml", ".yml"):
        if not path.is_file():
            raise _CommandError(f"{flag} file {path} does not exist")
        if path.suffix == ".json":
            try:
                value = json.loads(path.read_text())
            except json.JSONDecodeError as err:
                raise _CommandError(f"{flag} file {path} is not valid JSON: {err}") from None
        else:
            import yaml

            try:
                value = yaml.safe_load(path.read_text())
            except yaml.YAMLError as err:
                raise _CommandError(f"{flag} file {path} is not valid YAML: {err}") from None
    else:
        try:
            value = json.loads(text)
        except json.JSONDecodeError as err:
            raise _CommandError(
                f"{flag} is not valid JSON ({err}); {flag} must be a JSON object or a .json/.yaml "
                f"file, got {text!r}"
            ) from None
    if not isinstance(value, dict):
        raise _CommandError(f"{flag} must hold a mapping, got {type(value).__name__}")
    return value


def _env_config(text: str | None) -> dict:
    """``--env-config``: a JSON object, or the path of a .json / .yaml file holding one."""
    return _mapping_arg(text, "--env-config") or {}


def _add_backend(p: argparse.ArgumentParser, help_text: str) -> None:
    from dell_rl.cluster import BACKENDS

    p.add_argument("--backend", choices=BACKENDS, default=None, help=help_text)
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="the Ray cluster of --backend ray (what `ray start --head` prints; default "
                        "RAY_ADDRESS, else a Ray started on this machine for the command)")


@contextlib.contextmanager
def _backend_errors(args: argparse.Namespace, backend: str):
    """``--ray-address`` into ``RAY_ADDRESS``; a missing Ray or cluster as a command error."""
    if args.ray_address:
        if backend != "ray":
            raise _CommandError("--ray-address needs --backend ray")
        os.environ["RAY_ADDRESS"] = args.ray_address
    try:
        yield
    except (ImportError, ConnectionError) as err:
        if "ray" not in str(err).lower():
            raise
        raise _CommandError(str(err)) from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


# --- dell eval -------------------------------------------------------------------------------
@command("eval", "Closed-loop evaluation of a policy on the seeded evaluation routes.")
def _eval_command(p: argparse.ArgumentParser) -> Runner:
    # named here, not read from the registry: importing it (tensordict, torch) would cost every
    # `dell ... --help` ~4 s; tests/test_cli.py checks the names against the registry
    p.add_argument(
        "--policy",
        default="expert",
        help=f"registered policy name (built in: {', '.join(BUILTIN_POLICIES)}; more with "
             "dell_rl.evaluation.register_policy; default expert)",
    )
    p.add_argument("--run", dest="run_dir", type=Path, default=None, metavar="RUN_DIR",
                   help="drive the model a `dell lifelong` / `dell task` run trained (its checkpoint.pt) "
                        "instead of --policy; the env config defaults to the run's")
    p.add_argument("--routes-per-ability", type=_positive_int, default=10, metavar="N",
                   help="evaluation routes per ability (default 10)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="evaluation seed in [0, 64): selects the fixed route set (default 0)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="W",
                   help="worker processes; 1 runs in this process (default 1)")
    p.add_argument("--envs-per-worker", type=_positive_int, default=None, metavar="N",
                   help="routes each worker drives in lockstep, one batched policy call per step "
                        "(default 8 for a model policy, 1 for a policy that takes one frame)")
    p.add_argument("--abilities", default=None, metavar="A,B",
                   help=f"comma-separated abilities (default all: {','.join(ABILITIES)})")
    p.add_argument("--env-config", default=None, metavar="JSON|FILE",
                   help="env config: a JSON object or a .json/.yaml file")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.json",
                   help="write summary, per-route records, config and versions here (atomically)")
    _add_backend(p, "drive the routes in: this machine's processes, or --workers Ray tasks on a "
                    "Ray cluster (the same records; default local)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="where a model policy (--run) runs its batched forward in every worker (default cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.data.atomic import write_json_atomic
        from dell_rl.evaluation import evaluate, make_policy

        if args.out is not None and args.out.is_dir():
            raise _CommandError(f"--out {args.out} is a directory; give a file path")
        env_config = _env_config(args.env_config)
        name = args.policy
        if args.run_dir is not None:
            from dell_rl.study.run_policy import load_run

            try:
                run = load_run(args.run_dir)
            except _study_errors() as err:
                raise _CommandError(str(err)) from None
            policy, name = run["policy"], f"{run['strategy']} run {args.run_dir}"
            if args.env_config is None:
                env_config = dict(run["config"].data.env)
        else:
            policy = make_policy(args.policy)
        backend = args.backend or "local"
        with _backend_errors(args, backend):
            result = evaluate(
                policy,
                abilities=args.abilities,
                routes_per_ability=args.routes_per_ability,
                seed=args.seed,
                workers=args.workers,
                env_config=env_config,
                progress=not args.no_progress,
                envs_per_worker=args.envs_per_worker,
                backend=backend,
                device=args.device,
            )
        result.config["policy"] = name
        result.config["argv"] = args.argv
        cfg = result.config
        print(
            f"policy {name}: {len(cfg['abilities'])} abilities x "
            f"{cfg['routes_per_ability']} routes (evaluation seed {cfg['seed']}), "
            f"{cfg['workers']} worker(s), {cfg['wall_time']:.1f} s"
        )
        print(result.table())
        if args.out is not None:
            write_json_atomic(args.out, {**result.to_dict(), "versions": versions()})
            print(f"wrote {args.out}")
        return 0

    return run


# --- dell collect ----------------------------------------------------------------------------
@command("collect", "Expert rollouts on training routes into per-task storages (DIR/<ability>/).")
def _collect_command(p: argparse.ArgumentParser) -> Runner:
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--ability", choices=ABILITIES, help="collect this ability")
    which.add_argument("--all", action="store_true",
                       help="collect every ability, in lifelong order, at --scale x the paper's sizes")
    which.add_argument("--config", metavar="NAME|YAML",
                       help="collect every task of a study config (its data: section: dir, sizes, "
                            "workers, seed, env) — what `dell lifelong --config` trains on")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="(with --config) override a config value as `dell task` / `dell lifelong` do, "
                        "repeatable: --set data.dir=data/cpu-bev32 --set data.env.observation.bev_size=32")
    p.add_argument("--frames", type=_positive_int, default=None, metavar="N",
                   help="frames of --ability (default: its paper size x --scale)")
    p.add_argument("--scale", type=float, default=0.05, metavar="F",
                   help="fraction of the paper's task sizes (184K/146K/92K/78K/11K frames; default 0.05)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="dataset directory (required unless --config gives one)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="W",
                   help="collector processes; 1 collects in this process (default 1)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="collection seed in [0, 64): selects the block of training routes (default 0)")
    p.add_argument("--resume", action="store_true",
                   help="continue existing storages from their last complete episode")
    p.add_argument("--env-config", default=None, metavar="JSON|FILE",
                   help="env config: a JSON object or a .json/.yaml file")
    p.add_argument("--steps-per-batch", type=_positive_int, default=200, metavar="T",
                   help="env steps per worker between two commits (default 200)")
    p.add_argument("--envs-per-worker", type=_positive_int, default=None, metavar="N",
                   help="sub-envs each worker steps in lockstep, one batched TorchRL step for all "
                        "(default: up to 8, fewer for a small collection)")
    _add_backend(p, "collect on: this machine's processes, or --workers Ray actors on a Ray "
                    "cluster (default: the config's data.backend, else local)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.collectors import collect_task, task_frames
        from dell_rl.data.storage import StorageError

        if (args.all or args.config) and args.frames is not None:
            raise _CommandError("--frames applies to --ability; use --scale with --all")
        if not args.scale > 0:
            raise _CommandError(f"--scale must be > 0, got {args.scale}")
        if args.set and not args.config:
            raise _CommandError("--set overrides a study config: give --config NAME|YAML with it")
        if args.config:
            from dell_rl.study.config import load_config

            cfg = load_config(args.config).override(args.set)
            abilities = list(cfg.abilities)
            sizes = {a: cfg.data.frames(a) for a in abilities}
            out = args.out or cfg.data_dir
            env_config, workers, seed = dict(cfg.data.env), cfg.data.workers, cfg.data.seed
            perturbation, backend = cfg.data.perturbation, args.backend or cfg.data.backend
            resume = True  # a study's storages are completed, never refused
        else:
            if args.out is None:
                raise _CommandError("--out DIR is required with --ability / --all")
            abilities = list(ABILITIES) if args.all else [args.ability]
            sizes = {a: args.frames if args.frames is not None else task_frames(a, args.scale)
                     for a in abilities}
            out, env_config = args.out, _env_config(args.env_config)
            workers, seed, resume = args.workers, args.seed, args.resume
            perturbation, backend = None, args.backend or "local"
        for ability in abilities:
            frames = sizes[ability]
            try:
                with _backend_errors(args, backend):
                    st = collect_task(ability, frames, out, workers=workers, seed=seed,
                                      resume=resume, env_config=env_config, perturbation=perturbation,
                                      progress=not args.no_progress, steps_per_batch=args.steps_per_batch,
                                      envs_per_worker=args.envs_per_worker, backend=backend)
            except StorageError as err:
                raise _CommandError(str(err)) from None
            last = st.meta["rounds"][-1] if st.meta["rounds"] else {}
            rate = last.get("frames_per_s")
            print(f"{ability}: {len(st)} frames, {st.meta['episodes']} episodes"
                  + (f", {rate:.1f} frames/s" if rate else "") + f" -> {st.root}")
        return 0

    return run


# --- dell data -------------------------------------------------------------------------------
@command("data", "Inspect task storages; convert them to and from MCAP and Minari, import NPZ episodes.")
def _data_command(p: argparse.ArgumentParser) -> Runner:
    sub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)
    info = sub.add_parser("info", help="frames, episodes, keys (shapes, dtypes), ability, disk size",
                          description="Summarise a task storage or a dataset directory of them.")
    info.add_argument("path", type=Path, metavar="DIR", help="a task storage or a dataset directory")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    exp = sub.add_parser("export-mcap", help="write a task storage as MCAP logs (Foxglove-viewable)",
                         description="Write a task storage as MCAP files: one per episode (default) or per task.")
    exp.add_argument("storage", type=Path, metavar="STORAGE_DIR")
    exp.add_argument("out", type=Path, metavar="OUT_DIR")
    exp.add_argument("--per", choices=("episode", "task"), default="episode", help="one file per episode or per task")
    imp = sub.add_parser("import-mcap", help="rebuild a task storage from MCAP logs",
                         description="Rebuild a task storage (exactly) from MCAP files written by export-mcap.")
    imp.add_argument("src", type=Path, metavar="MCAP_DIR_OR_FILE")
    imp.add_argument("storage", type=Path, metavar="STORAGE_DIR")
    npz = sub.add_parser("import-npz", help="a directory of episode .npz files -> a task storage",
                         description="Convert one .npz per episode (arrays named like 'obs/bev', time first; "
                                     "see dell_rl.data.npz_io) into a task storage.")
    npz.add_argument("src", type=Path, metavar="NPZ_DIR")
    npz.add_argument("storage", type=Path, metavar="STORAGE_DIR")
    npz.add_argument("--ability", required=True, choices=ABILITIES)
    mex = sub.add_parser("export-minari", help="write a task storage as a Minari dataset (HDF5)",
                         description="Write a task storage as the Minari dataset OUT_DIR/DATASET_ID "
                                     "(data/main_data.hdf5 + metadata.json; see dell_rl.data.minari_io).")
    mex.add_argument("storage", type=Path, metavar="STORAGE_DIR")
    mex.add_argument("out", type=Path, metavar="OUT_DIR")
    mex.add_argument("--dataset-id", default=None, metavar="ID", help="Minari dataset id (default dell-<ability>-v0)")
    mim = sub.add_parser("import-minari", help="a Minari dataset -> a task storage",
                         description="Convert a Minari dataset (its directory, data/ directory or main_data.hdf5) "
                                     "into a task storage; see dell_rl.data.minari_io for the key mapping.")
    mim.add_argument("src", type=Path, metavar="SRC")
    mim.add_argument("storage", type=Path, metavar="STORAGE_DIR")
    mim.add_argument("--ability", required=True, choices=ABILITIES)
    mim.add_argument("--key-map", default=None, metavar="JSON",
                     help='contract key -> path in an episode group, e.g. \'{"obs/bev": "observations/camera_bev"}\' '
                          "(inline JSON or a .json file)")

    def run(args: argparse.Namespace) -> int:
        if args.data_command == "info":
            return _data_info(args)
        from dell_rl.data.mcap_io import export_mcap, import_mcap
        from dell_rl.data.storage import StorageError

        try:
            if args.data_command == "export-mcap":
                files = export_mcap(args.storage, args.out, per=args.per)
                print(f"wrote {len(files)} MCAP file(s) to {args.out}")
                return 0
            if args.data_command == "export-minari":
                from dell_rl.data.minari_io import export_minari

                print(f"wrote Minari dataset {export_minari(args.storage, args.out, dataset_id=args.dataset_id)}")
                return 0
            if args.data_command == "import-npz":
                from dell_rl.data.npz_io import import_npz

                st = import_npz(args.src, args.storage, args.ability)
            elif args.data_command == "import-minari":
                from dell_rl.data.minari_io import import_minari

                st = import_minari(args.src, args.storage, args.ability, key_map=_mapping_arg(args.key_map, "--key-map"))
            else:
                st = import_mcap(args.src, args.storage)
            print(f"{st.ability}: {len(st)} frames, {st.meta['episodes']} episodes -> {st.root}")
        except (StorageError, FileNotFoundError, ImportError) as err:
            raise _CommandError(str(err)) from None
        return 0

    return run


def _data_info(args: argparse.Namespace) -> int:
    """``dell data info``: summarise a task storage or a dataset directory of them."""
    from dell_rl.data.storage import META_FILE, StorageError, TaskStorage

    path = args.path
    if not path.is_dir():
        raise _CommandError(f"{path} is not a directory")
    roots = [path] if (path / META_FILE).exists() else sorted(
        (d for d in path.iterdir() if (d / META_FILE).exists() and not d.name.startswith(".")),
        key=lambda d: (ABILITIES.index(d.name) if d.name in ABILITIES else len(ABILITIES), d.name),
    )
    if not roots:
        raise _CommandError(f"no task storage in {path} (no {META_FILE} in it or its sub-directories)")
    try:
        infos = [TaskStorage.open(r).info() for r in roots]
    except StorageError as err:
        raise _CommandError(str(err)) from None
    if args.json:
        print(json.dumps(infos if len(infos) > 1 else infos[0], indent=1))
        return 0
    for i, inf in enumerate(infos):
        if i:
            print()
        state = "complete" if inf["complete"] else f"incomplete (target {inf['target_frames']})"
        print(f"{inf['ability']}: {inf['frames']} frames, {inf['episodes']} episodes, "
              f"{inf['rounds']} round(s), {state}, {_size(inf['disk_bytes'])} on disk  [{inf['path']}]")
        width = max((len(k) for k in inf["keys"]), default=0)
        for k, spec in inf["keys"].items():
            print(f"  {k:<{width}}  {spec['dtype']:<8} {list(spec['shape'])}")
    total = sum(inf["disk_bytes"] for inf in infos)
    if len(infos) > 1:
        print(f"\n{len(infos)} tasks, {sum(inf['frames'] for inf in infos)} frames, {_size(total)} on disk")
    return 0


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return f"{n:.1f} TiB"


# --- dell lifelong / benchmark / task / dagger-study / report ------------------------------------
class _DeviceShorthand(argparse.Action):
    """``--device X``: the same as ``--set train.device=X`` (and checked the same way)."""

    def __call__(self, parser, namespace, value, option_string=None) -> None:
        namespace.set = [*(namespace.set or []), f"train.device={value}"]


def _add_study_config(p: argparse.ArgumentParser, help_text: str, default: str | None = "default") -> None:
    p.add_argument("--config", default=default, metavar="NAME|YAML", help=help_text)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value (YAML), repeatable: --set model.smooth_l1_beta=0.1 "
                        "--set train.epochs=5")
    p.add_argument("--device", action=_DeviceShorthand, choices=("auto", "cpu", "cuda"),
                   help="where the model trains, refits and drives the evaluation routes: "
                        "shorthand for --set train.device=DEVICE (default: the config's, auto)")


def _study_config(args: argparse.Namespace):
    from dell_rl.study.config import load_config

    return load_config(args.config).override(args.set)


def _study_errors():
    from dell_rl.data.storage import StorageError
    from dell_rl.trainers.checkpoint import CheckpointError

    return (StorageError, CheckpointError, FileNotFoundError)


def _report_line(report: Path) -> str:
    """The last line of a command that wrote a report: where it and its plots are."""
    plots = report.parent / "plots"
    names = sorted(p.name for p in plots.glob("*.png"))
    return f"report: {report} (plots in {plots}/: {', '.join(names) or 'none'})"


def _config_differences(a, b, limit: int = 4) -> str:
    """The first ``limit`` settings (``section.key: A vs B``) in which two configs differ."""
    def flat(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", v

    fa, fb = dict(flat(a.to_dict())), dict(flat(b.to_dict()))
    unset = object()
    diff = [f"{k}: {_shown(fa.get(k, unset), unset)} vs {_shown(fb.get(k, unset), unset)}"
            for k in sorted(set(fa) | set(fb)) if fa.get(k, unset) != fb.get(k, unset)]
    more = f", and {len(diff) - limit} more" if len(diff) > limit else ""
    return "; ".join(diff[:limit]) + more


def _shown(value, unset) -> str:
    return "(unset)" if value is unset else repr(value)


def _resumed_run(args: argparse.Namespace):
    """``(config, strategy, seed)`` of ``--resume RUN_DIR``: what the run directory records;
    flags that contradict it are refused, naming both values."""
    from dell_rl.lifelong import parse_strategies
    from dell_rl.study.protocol import recorded_run

    run_dir = args.resume
    try:
        rec = recorded_run(run_dir)
    except _study_errors() as err:
        raise _CommandError(str(err)) from None
    cfg, strategy, seed = rec["config"], rec["strategy"], rec["seed"]
    refused = []
    if args.strategy is not None:
        (asked,) = parse_strategies(args.strategy)
        if asked != strategy:
            refused.append(f"--strategy {asked}, but {run_dir} is a run of strategy {strategy}")
    if args.seed is not None and args.seed != seed:
        refused.append(f"--seed {args.seed}, but {run_dir} is a run of seed {seed}")
    if args.config is not None or args.set or args.dagger:
        from dell_rl.study.config import load_config

        asked_cfg = load_config(args.config).override(args.set) if args.config else cfg.override(args.set)
        if args.dagger:
            asked_cfg = asked_cfg.replace(dagger={"enabled": True})
        flags = " ".join([f"--config {args.config}"] * bool(args.config) + [f"--set {a}" for a in args.set]
                         + ["--dagger"] * bool(args.dagger))
        if asked_cfg.hash() != cfg.hash():
            refused.append(
                f"{flags} gives config {asked_cfg.name!r} (hash {asked_cfg.hash()}), but {run_dir} was "
                f"written with config {cfg.name!r} (hash {cfg.hash()}): "
                f"{_config_differences(asked_cfg, cfg)}")
        else:
            cfg = asked_cfg  # the same run; worker counts and logging may differ
    if refused:
        raise _CommandError("; ".join(refused) + f". `dell lifelong --resume {run_dir}` alone continues "
                            "the run as it was started; give another --out to start a new run")
    return cfg, strategy, seed


@command("lifelong", "One lifelong run: train the five tasks in order, evaluate after each.")
def _lifelong_command(p: argparse.ArgumentParser) -> Runner:
    _add_study_config(p, "study config: a name in configs/ (tiny, default, paper) or a YAML path "
                         "(default default; with --resume, the run's own)", default=None)
    p.add_argument("--strategy", default=None, metavar="S",
                   help="finetune, er, packnet, ewc, lwf, dell, dell-no-ffem, dell-no-tfem, "
                        "dell-no-etd or joint (default dell; with --resume, the run's own)")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="run seed (default 0; with --resume, the run's own)")
    p.add_argument("--out", type=Path, default=None, metavar="RUN_DIR",
                   help="run directory (default runs/<config>/<strategy>/seed_<N>)")
    p.add_argument("--resume", type=Path, default=None, metavar="RUN_DIR",
                   help="continue the run in RUN_DIR from its checkpoint, with the config, strategy "
                        "and seed it records (flags that contradict them are refused)")
    p.add_argument("--dagger", action="store_true",
                   help="DAgger rounds during every task (the config's dagger: section, enabled)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.lifelong import parse_strategies
        from dell_rl.study.protocol import REPORT_FILE, run_lifelong
        from dell_rl.study.report import comparison_notes, comparison_table

        if args.resume and args.out and args.resume != args.out:
            raise _CommandError("give the run directory once: --resume RUN_DIR (or --out RUN_DIR)")
        if args.resume:
            cfg, strategy, seed = _resumed_run(args)
            out = args.resume
        else:
            (strategy,) = parse_strategies(args.strategy or "dell")
            seed = 0 if args.seed is None else args.seed
            args.config = args.config or "default"
            cfg = _study_config(args)
            if args.dagger:
                cfg = cfg.replace(dagger={"enabled": True})
            out = args.out or Path("runs") / cfg.name / strategy / f"seed_{seed}"
        try:
            results = run_lifelong(cfg, strategy, seed, out, resume=args.resume is not None,
                                   progress=not args.no_progress)
        except _study_errors() as err:
            raise _CommandError(str(err)) from None
        if _main_rank():
            print(comparison_table([results]))
            print(comparison_notes([results]))
            print(f"wrote {out / 'results.json'}")
            print(_report_line(out / REPORT_FILE))
        return 0

    return run


@command("benchmark", "Many lifelong runs (strategies x seeds), resumable, and one combined report.")
def _benchmark_command(p: argparse.ArgumentParser) -> Runner:
    _add_study_config(p, "study config (default default)")
    p.add_argument("--strategies", default="finetune,er,packnet,dell", metavar="S1,S2,...",
                   help="comma-separated strategies (default finetune,er,packnet,dell)")
    p.add_argument("--seeds", type=_positive_int, default=3, metavar="N", help="seeds 0..N-1 (default 3)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="benchmark directory (default runs/benchmark-<config>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.study.benchmark import run_benchmark
        from dell_rl.study.report import comparison_notes, comparison_table
        from dell_rl.study.results import load_results

        cfg = _study_config(args)
        out = args.out or Path("runs") / f"benchmark-{cfg.name}"
        try:
            report = run_benchmark(cfg, args.strategies, args.seeds, out, progress=not args.no_progress)
        except _study_errors() as err:
            raise _CommandError(str(err)) from None
        from dell_rl.lifelong import parse_strategies
        from dell_rl.study.benchmark import run_dirs

        seeds = list(range(args.seeds))
        results = [load_results(d) for d in run_dirs(out, parse_strategies(args.strategies), seeds)]
        print(comparison_table(results))
        print(comparison_notes(results))
        print(_report_line(report))
        return 0

    return run


@command("task", "Learn one ability as a first task and evaluate it closed loop (quick experiments).")
def _task_command(p: argparse.ArgumentParser) -> Runner:
    _add_study_config(p, "study config: its storage of the ability, train:, eval: (default default)")
    p.add_argument("--ability", required=True, choices=ABILITIES)
    p.add_argument("--strategy", default="finetune", metavar="S",
                   help="whose model and eval policy (default finetune: the baseline; dell for DeLL)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="run seed (default 0)")
    p.add_argument("--dagger", action=argparse.BooleanOptionalAction, default=None,
                   help="the config's DAgger rounds during the main stage, or none (--no-dagger); "
                        "default: as the config's dagger.enabled says")
    p.add_argument("--routes", type=_positive_int, default=None, metavar="N",
                   help="evaluation routes (default the config's eval.routes_per_ability)")
    p.add_argument("--out", type=Path, default=None, metavar="RUN_DIR",
                   help="run directory (default runs/task-<config>/<strategy>/<ability>/seed_<N>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.study.single_task import run_single_task

        cfg = _study_config(args)
        out = args.out or Path("runs") / f"task-{cfg.name}" / args.strategy / args.ability / f"seed_{args.seed}"
        try:
            row = run_single_task(cfg, args.strategy, args.ability, args.seed, out, dagger=args.dagger,
                                  routes=args.routes, progress=not args.no_progress)
        except _study_errors() as err:
            raise _CommandError(str(err)) from None
        if not _main_rank():
            return 0
        print(f"{args.strategy} on {args.ability} (seed {args.seed}): SR {row['success_rate']:.1f} %, "
              f"DS {row['driving_score']:.1f} over {row['routes']} routes; {row['frames_seen']} frames "
              f"seen in {row['train_wall_time_s']:.0f} s ({row['dagger_frames']} DAgger frames)")
        print(f"wrote {out / 'results.json'}")
        return 0

    return run


@command("dagger-study", "DAgger vs plain imitation at equal expert-labelled frames, per ability.")
def _dagger_study_command(p: argparse.ArgumentParser) -> Runner:
    _add_study_config(p, "study config: its storages, train: and dagger: sections (default default)")
    p.add_argument("--strategy", default="finetune", metavar="S",
                   help="whose model both arms train (default finetune: the baseline model)")
    p.add_argument("--seeds", type=_positive_int, default=3, metavar="N", help="seeds 0..N-1 (default 3)")
    p.add_argument("--abilities", default=None, metavar="A,B", help="comma-separated (default the config's)")
    p.add_argument("--routes", type=_positive_int, default=None, metavar="N",
                   help="evaluation routes per ability (default the config's eval.routes_per_ability)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="study directory (default runs/dagger-<config>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.study.dagger_study import markdown_table, run_dagger_study

        cfg = _study_config(args)
        out = args.out or Path("runs") / f"dagger-{cfg.name}"
        abilities = args.abilities.split(",") if args.abilities else None
        try:
            summary = run_dagger_study(cfg, args.seeds, out, strategy=args.strategy, abilities=abilities,
                                       routes=args.routes, progress=not args.no_progress)
        except _study_errors() as err:
            raise _CommandError(str(err)) from None
        print(markdown_table(summary))
        print(f"wrote {out / 'dagger_study.json'}")
        return 0

    return run


def _labelled_run(text: str) -> tuple[str | None, Path]:
    label, sep, path = text.partition("=")
    if not sep:
        return None, Path(text)
    if not label or not path:
        raise argparse.ArgumentTypeError(f"expected RUN_DIR or LABEL=RUN_DIR, got {text!r}")
    return label, Path(path)


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"not valid JSON ({err}): {text!r}") from None
    if not isinstance(value, dict) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                              for v in value.values()):
        raise argparse.ArgumentTypeError(f"expected a JSON object of numbers, got {text!r}")
    return value


def _strengths(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers such as 1,2; got {text!r}") from None
    if not values or any(not (math.isfinite(v) and v > 0) for v in values):
        raise argparse.ArgumentTypeError(f"strengths must be finite numbers > 0 (e.g. 1,2); got {text!r}")
    return values


@command("shift-study", "Robustness to sensor confounders (or a spurious brake cue): trained runs driven clean and shifted on the same routes.")
def _shift_study_command(p: argparse.ArgumentParser) -> Runner:
    p.add_argument("runs", type=_labelled_run, nargs="+", metavar="[LABEL=]RUN_DIR",
                   help="run directories of `dell task` / `dell lifelong` runs trained without confounders; "
                        "runs with one label are one model's seeds (default label: the run's strategy)")
    p.add_argument("--strengths", type=_strengths, default=None, metavar="S1,S2",
                   help="confounder strengths, multiples of dell_rl.study.shift_study.SHIFT_UNIT (default 1,2)")
    p.add_argument("--unit", type=_json_object, default=None, metavar="JSON",
                   help='the confounders at strength 1, e.g. \'{"bev_noise": 0.1}\' for BEV noise alone '
                        "(default SHIFT_UNIT: all four)")
    p.add_argument("--cue", action="store_true",
                   help="the spurious brake cue instead: runs trained with data.env.confounders.brake_cue "
                        "(and controls without it) driven with the cue following the expert, at random, and "
                        "without it (not with --strengths / --unit)")
    p.add_argument("--routes-per-ability", type=_positive_int, default=50, metavar="N",
                   help="evaluation routes per ability, the same at every level (default 50)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="evaluation seed in [0, 64) (default 0)")
    p.add_argument("--abilities", default=None, metavar="A,B",
                   help="comma-separated abilities every run drives (default: the ones each run learned)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="W", help="worker processes (default 1)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="study directory: shift_study.json, shift_study.md, runs/ (read back on a rerun)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.study.shift_study import (
            DEFAULT_STRENGTHS,
            REPORT_FILE,
            SHIFT_UNIT,
            markdown_table,
            run_shift_study,
        )

        abilities = args.abilities.split(",") if args.abilities else None
        if args.cue and (args.strengths or args.unit):
            raise _CommandError("--cue drives the brake cue's three levels; it takes no --strengths or --unit")
        try:
            study = run_shift_study(args.runs, args.out, strengths=args.strengths or DEFAULT_STRENGTHS,
                                    unit=args.unit or SHIFT_UNIT, cue=args.cue,
                                    routes_per_ability=args.routes_per_ability, seed=args.seed,
                                    workers=args.workers, abilities=abilities, progress=not args.no_progress)
        except (*_study_errors(), ValueError) as err:
            raise _CommandError(str(err)) from None
        print(markdown_table(study))
        print(f"wrote {args.out / REPORT_FILE}")
        return 0

    return run


@command("report", "Write report.md and plots from run directories (results.json files).")
def _report_command(p: argparse.ArgumentParser) -> Runner:
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="run directories, or directories to search for results.json")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where report.md goes")

    def run(args: argparse.Namespace) -> int:
        from dell_rl.study.report import (
            comparison_notes,
            comparison_table,
            machine_description,
            write_report,
        )
        from dell_rl.study.results import find_runs, load_results

        dirs = []
        for r in args.runs:
            found = [r] if (r / "results.json").exists() else find_runs(r)
            if not found:
                raise _CommandError(f"no results.json in or below {r}")
            dirs += found
        path = write_report(dirs, args.out, machine=machine_description())
        results = [load_results(d) for d in dirs]
        print(comparison_table(results))
        print(comparison_notes(results))
        print(_report_line(path))
        return 0

    return run


if __name__ == "__main__":
    sys.exit(main())
