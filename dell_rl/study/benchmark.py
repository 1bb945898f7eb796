"""Many lifelong runs (strategies × seeds) and one combined report: ``dell benchmark``.

Runs live in ``OUT/<strategy>/seed_<s>/`` (each a :func:`~dell_rl.study.protocol.run_lifelong`
run directory). The benchmark is resumable as a whole: a finished run is read back, an
interrupted one resumes from its checkpoint, a missing one starts. The report
(``OUT/report.md``, plots in ``OUT/plots/``) gives mean ± 95 % CI over seeds; the runs write no
report of their own (``dell report RUN_DIR --out RUN_DIR`` gives one).

Example:
    >>> from dell_rl.study.benchmark import run_dirs
    >>> [p.as_posix() for p in run_dirs("out", ["finetune", "dell"], [0, 1])]
    ['out/finetune/seed_0', 'out/finetune/seed_1', 'out/dell/seed_0', 'out/dell/seed_1']
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from dell_rl.lifelong import parse_strategies
from dell_rl.study.config import StudyConfig, load_config
from dell_rl.study.protocol import CHECKPOINT_FILE, RESULTS_FILE, run_lifelong
from dell_rl.study.report import machine_description, write_report

__all__ = ["machine_description", "run_benchmark", "run_dirs"]

logger = logging.getLogger(__name__)


def run_dirs(out_dir: str | Path, strategies: Sequence[str], seeds: Sequence[int]) -> list[Path]:
    """The run directory of every (strategy, seed), strategies first."""
    return [Path(out_dir) / s / f"seed_{seed}" for s in strategies for seed in seeds]


def run_benchmark(config: StudyConfig | str | Path, strategies: Sequence[str] | str,
                  seeds: Sequence[int] | int, out_dir: str | Path, *, progress: bool = True) -> Path:
    """Run every strategy for every seed (resuming what exists), then write the report.

    Args:
        config: a :class:`StudyConfig`, config name or YAML path.
        strategies: names (or a comma-separated string).
        seeds: seeds, or a count ``n`` meaning seeds ``0..n-1``.
        out_dir: the benchmark directory.
    Returns:
        the path of ``report.md``.
    """
    cfg = config if isinstance(config, StudyConfig) else load_config(config)
    names = parse_strategies(strategies)
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise ValueError("seeds: give at least one seed")
    dirs = run_dirs(out_dir, names, seed_list)
    for run_dir, (name, seed) in zip(dirs, [(n, s) for n in names for s in seed_list], strict=True):
        resume = (run_dir / CHECKPOINT_FILE).exists() or (run_dir / RESULTS_FILE).exists()
        logger.info("%s seed %d -> %s%s", name, seed, run_dir, " (resume)" if resume else "")
        run_lifelong(cfg, name, seed, run_dir, resume=resume, progress=progress, report=False)
    return write_report(dirs, out_dir, title=f"dell-rl lifelong benchmark ({cfg.name})",
                        machine=machine_description())
