"""The single-task tables of README: every ``dell task`` run under one or more directories, as
markdown (with ``--summary``: the mean SR by ability and strategy over the run seeds; with
``--ceiling FILE``, the per-ability SR of a ``dell eval --policy expert_plan --out FILE``
beside it)::

    python tools/task_table.py docs/results/task-cpu-fb
    python tools/task_table.py --summary --ceiling docs/results/expert-ceiling/expert_plan_50_seed1.json \\
        docs/results/task-cpu-fb docs/results/task-cpu-d10k
"""

import argparse

from dell_rl.study.single_task import task_summary, task_table

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="+", metavar="RUNS_DIR")
    parser.add_argument("--summary", action="store_true", help="mean SR by ability and strategy")
    parser.add_argument("--ceiling", metavar="EVAL_JSON", help="(--summary) the expert_plan eval beside each row")
    args = parser.parse_args()
    if args.ceiling and not args.summary:
        parser.error("--ceiling goes with --summary")
    print(task_summary(args.roots, args.ceiling) if args.summary else task_table(args.roots))
