"""The single-task table of README: every ``dell task`` run under a directory, as markdown::

    python tools/task_table.py docs/results/task-cpu
"""

import sys

from dell_rl.study.single_task import task_table

if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python tools/task_table.py RUNS_DIR")
    print(task_table(sys.argv[1]))
