"""How the trajectory knowledge space grows over a config's tasks: the TKS of the config's DeLL
model refit on each task's expert waypoints as the trainer refits it (``--refits`` times a task,
``train.refit.max_points`` frames each), frozen at the task's end, in the protocol's order::

    python tools/trajectory_space_growth.py --config cpu
    python tools/trajectory_space_growth.py --config cpu --set model.dpmm_axis_ties=0

Prints, after each task, the anchors after each refit (``K_t``) and, for the fresh frames of
every ability seen so far (1,000 frames an ability, drawn apart from the refits): how many
components they select, the share assigned to components born in that ability's own task, and
the share still on the component it was assigned at the end of its own task
(:class:`~dell_rl.study.probes.ComponentTasks`). The TKS clusters expert waypoints, not the
network's features, so no training runs. Needs the config's task storages (``dell collect``).
"""

import argparse

import torch

from dell_rl.modules import make_model
from dell_rl.study.config import load_config
from dell_rl.study.probes import ComponentTasks
from dell_rl.study.protocol import open_tasks
from dell_rl.trainers.refit import refit_trajectory_space, sample_rows, trajectory_space_points


def growth(cfg, refits: int, seed: int):
    """Yield ``(ability, [K_t after each refit], {ability seen: (components its frames select,
    own-task share, same-component share)})``."""
    torch.manual_seed(seed)
    model = make_model(cfg.model)
    generator = torch.Generator().manual_seed(seed)
    tasks = open_tasks(cfg)
    probes, tasks_of = {}, ComponentTasks()
    for ability, data in tasks.items():
        ks = [refit_trajectory_space(model, data, generator, cfg.train.refit.max_points,
                                     cfg.train.refit.n_laps) for _ in range(refits)]
        model.trajectory_space.end_task()
        probes[ability] = trajectory_space_points(
            model, data, sample_rows(len(data), 1000, torch.Generator().manual_seed(seed + 1)))
        shares = tasks_of.after_task(model.trajectory_space, ability, probes)
        yield ability, ks, {a: (len(model.trajectory_space.assign(w).unique()),
                                shares[a]["own_task"], shares[a]["same_component"]) for a, w in probes.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--refits", type=int, default=3, help="TKS refits per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = parser.parse_args()
    if args.refits < 1:
        parser.error("--refits must be >= 1")
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config).override(args.set)
    print(f"| after task | K_t after each refit (cap {cfg.model.trajectory_anchors_max}) | per ability: "
          "components selected, % on components born in its task, % on its own task's component |")
    print("|---|---|---|")
    for ability, ks, used in growth(cfg, args.refits, args.seed):
        print(f"| {ability} | {', '.join(map(str, ks))} | " + "; ".join(
            f"{a} {n}, {100 * own:.0f} %, {100 * same:.0f} %" for a, (n, own, same) in used.items())
            + " |", flush=True)
