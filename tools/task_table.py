"""The single-task tables of README: every ``dell task`` run under a directory, as markdown
(with ``--summary``: the mean SR by ability and strategy over the run seeds)::

    python tools/task_table.py docs/results/task-cpu
    python tools/task_table.py --summary docs/results/task-cpu
"""

import sys

from dell_rl.study.single_task import task_summary, task_table

if __name__ == "__main__":
    args = sys.argv[1:]
    summary = args[:1] == ["--summary"]
    if len(args) != 1 + summary:
        sys.exit("usage: python tools/task_table.py [--summary] RUNS_DIR")
    print((task_summary if summary else task_table)(args[-1]))
