"""The single-task tables of README: every ``dell task`` run under one or more directories, as
markdown (with ``--summary``: the mean SR by ability and strategy over the run seeds; with
``--ceiling FILE``, the per-ability SR of a ``dell eval --policy expert_plan --out FILE``
beside it)::

    python tools/task_table.py docs/results/task-cpu-fb
    python tools/task_table.py --summary --ceiling docs/results/expert-ceiling/expert_plan_50_seed1.json \\
        docs/results/task-cpu-fb docs/results/task-cpu-d10k
    python tools/task_table.py --summary --eval eval_seed2.json \\
        --ceiling docs/results/expert-ceiling/expert_plan_50_seed2.json docs/results/task-cpu-cap12k
"""

import argparse

from dell_rl.study.single_task import task_summary, task_table

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="+", metavar="RUNS_DIR")
    parser.add_argument("--summary", action="store_true", help="mean SR by ability and strategy")
    parser.add_argument("--ceiling", metavar="EVAL_JSON", help="(--summary) the expert_plan eval beside each row")
    parser.add_argument("--eval", metavar="NAME", help="(--summary) each run's SR from the `dell eval --run RUN_DIR "
                        "--out RUN_DIR/NAME` beside its results.json, e.g. another evaluation seed")
    args = parser.parse_args()
    if (args.ceiling or args.eval) and not args.summary:
        parser.error("--ceiling and --eval go with --summary")
    print(task_summary(args.roots, args.ceiling, args.eval) if args.summary else task_table(args.roots))
