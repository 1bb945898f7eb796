"""dell_rl.study"""

from dell_rl.study.report import comparison_table, find_runs, load_results, write_report
from dell_rl.study.statistics import format_mean_ci, mean_ci

__all__ = [
    "comparison_table",
    "find_runs",
    "format_mean_ci",
    "load_results",
    "mean_ci",
    "write_report",
]
