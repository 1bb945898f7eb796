"""dell_rl.study: the lifelong protocol runner, the multi-seed benchmark, the report.

* :func:`run_lifelong` — one run (a strategy, a seed) → ``RUN_DIR/results.json`` and its own
  ``report.md`` (``dell lifelong``); :func:`recorded_run` — what a run directory is a run of
  (``dell lifelong --resume RUN_DIR``);
* :func:`run_benchmark` — strategies × seeds, resumable, one report (``dell benchmark``);
* :func:`write_report` — ``report.md`` and plots from run directories (``dell report``);
  :func:`comparison_table` and :func:`comparison_notes` — the terminal's table and the notes under it;
* :func:`load_results` / :func:`find_runs` — a run directory's ``results.json``, and every one
  below a folder (:mod:`dell_rl.study.results`, with the schema);
* :class:`StudyConfig` / :func:`load_config` — the typed study config (``configs/<name>.yaml``).
"""

from dell_rl.study.benchmark import run_benchmark, run_dirs
from dell_rl.study.config import DataConfig, EvalConfig, StudyConfig, config_path, load_config
from dell_rl.study.protocol import RESULTS_FILE, open_tasks, recorded_run, run_lifelong
from dell_rl.study.report import (
    comparison_notes,
    comparison_table,
    machine_description,
    write_report,
)
from dell_rl.study.results import find_runs, load_results
from dell_rl.study.statistics import format_mean_ci, mean_ci

__all__ = [
    "RESULTS_FILE",
    "DataConfig",
    "EvalConfig",
    "StudyConfig",
    "comparison_notes",
    "comparison_table",
    "config_path",
    "find_runs",
    "format_mean_ci",
    "load_config",
    "load_results",
    "machine_description",
    "mean_ci",
    "open_tasks",
    "recorded_run",
    "run_benchmark",
    "run_dirs",
    "run_lifelong",
    "write_report",
]
