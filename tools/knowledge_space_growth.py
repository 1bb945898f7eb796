"""How a knowledge space grows over the five tasks, and which task's components each ability uses.

Refits a fresh knowledge space task by task as the trainer does (``--refits`` refits of
``train.refit.max_points`` frames, then ``end_task``) and prints, after each task, the anchors
after each refit and, for 1,000 fresh frames of every ability seen so far: how many components
they select, the share assigned to components born in that ability's own task, and the share
still on the component it was assigned at the end of its own task
(:class:`~dell_rl.study.probes.ComponentTasks`).

    python tools/knowledge_space_growth.py --config cpu                     # TKS, expert waypoints
    python tools/knowledge_space_growth.py --config cpu --set model.dpmm_axis_ties=0
    python tools/knowledge_space_growth.py --space feature --run runs/cpu/dell/seed_1 --set model.dpmm_gamma0=1

The trajectory space (TKS) clusters expert waypoints, so no network is needed. The feature
space (FKS) clusters a trained network's fused features: ``--run`` names a DeLL run whose final
checkpoint computes them (its config, overridden by ``--set``, shapes the fresh space). With
the backbone and scene decoder frozen after task 1 (the paper's protocol) these are the features
the run's refits of tasks 2-5 saw; task 1's refits saw the decoder still training, and the
space's map, scaling and prior here come from trained features (``model.
dpmm_feature_restart_first_task``'s reading). Needs the config's task storages (``dell collect``).
"""

import argparse

import torch

from dell_rl.modules import make_model
from dell_rl.study.config import load_config
from dell_rl.study.probes import ComponentTasks
from dell_rl.study.protocol import open_tasks
from dell_rl.study.run_policy import load_run
from dell_rl.trainers.refit import SPACE_POINTS, sample_rows


def growth(cfg, space_name: str, net, refits: int, seed: int):
    """Yield ``(ability, [K after each refit], {ability seen: (components its frames select,
    own-task share, same-component share)})``; ``net`` computes the points (the fused features
    of a trained model, or the route frame of the waypoints)."""
    torch.manual_seed(seed)
    space = getattr(make_model(cfg.model), f"{space_name}_space")
    points = SPACE_POINTS[space_name]
    generator = torch.Generator().manual_seed(seed)
    probes, tasks_of = {}, ComponentTasks()
    for ability, data in open_tasks(cfg).items():
        ks = []
        for _ in range(refits):
            rows = sample_rows(len(data), cfg.train.refit.max_points, generator)
            ks.append(space.refit(points(net, data, rows), n_laps=cfg.train.refit.n_laps))
        space.end_task()
        probes[ability] = points(net, data, sample_rows(len(data), 1000, torch.Generator().manual_seed(seed + 1)))
        shares = tasks_of.after_task(space, ability, probes)
        yield ability, ks, {a: (len(space.assign(x).unique()), shares[a]["own_task"], shares[a]["same_component"])
                            for a, x in probes.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--space", choices=("trajectory", "feature"), default="trajectory")
    parser.add_argument("--config", default="cpu", help="the study config (trajectory space)")
    parser.add_argument("--run", help="a DeLL run directory whose network computes the fused features (feature space)")
    parser.add_argument("--refits", type=int, default=3, help="refits per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = parser.parse_args()
    if args.refits < 1:
        parser.error("--refits must be >= 1")
    if args.space == "feature" and not args.run:
        parser.error("--space feature needs --run RUN_DIR: the fused features come from a trained DeLL network")
    torch.set_num_threads(args.threads)
    if args.run:
        run = load_run(args.run)
        cfg, net = run["config"].override(args.set), run["model"]
    else:
        cfg = load_config(args.config).override(args.set)
        net = make_model(cfg.model)
    cap = getattr(cfg.model, f"{args.space}_anchors_max")
    print(f"| after task | K after each refit (cap {cap}) | per ability: "
          "components selected, % on components born in its task, % on its own task's component |")
    print("|---|---|---|")
    for ability, ks, used in growth(cfg, args.space, net, args.refits, args.seed):
        print(f"| {ability} | {', '.join(map(str, ks))} | " + "; ".join(
            f"{a} {n}, {100 * own:.0f} %, {100 * same:.0f} %" for a, (n, own, same) in used.items())
            + " |", flush=True)
