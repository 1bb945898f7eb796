"""Which loss trains the shared perception: the gradient norm of every ``loss_*`` term into the
backbone, aux heads and scene decoder (and into the planning part), over the first steps of
training a config's model on one ability's expert frames, the knowledge spaces fitted as the
trainer fits them at the start of a task::

    python tools/loss_gradients.py --config cpu --ability GiveWay --strategies dell,finetune --steps 300
    python tools/loss_gradients.py --config cpu --ability GiveWay --strategies dell --set model.waypoint_aux=true

Prints one row per ``--every`` steps: step, strategy, each term's value, its gradient norm into
the shared part and into the rest. Needs the config's task storage (``dell collect``).
"""

import argparse

import torch

from dell_rl.lifelong import make_strategy
from dell_rl.objectives import term_gradient_norms, total_loss
from dell_rl.study.config import load_config
from dell_rl.study.protocol import model_for, open_tasks
from dell_rl.trainers import KnowledgeSpaceRefit, make_loss, make_optimizer


def rows(cfg, data, strategy_name: str, steps: int, every: int, seed: int):
    strategy = make_strategy(strategy_name, cfg.strategy_config(strategy_name))
    model = model_for(cfg, strategy, seed)
    r = cfg.train.refit
    refit = KnowledgeSpaceRefit(model, r.max_points, r.every_epoch, r.n_laps, r.batch_size)
    refit.before_task(0, data, torch.Generator().manual_seed(seed))  # as the trainer starts a task
    refit.refit_features(0, data, torch.Generator().manual_seed(seed))
    model.train()
    loss = make_loss(model, cfg.train)
    model.compute_aux = bool(loss.sem_coef or loss.det_coef)
    shared = list(model.backbone_parameters())
    heads = list(model.head_parameters())
    opt = make_optimizer([p for p in model.parameters() if p.requires_grad], cfg.train)
    order = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed))
    bs = cfg.train.batch_size
    for step in range(steps):
        start = (step * bs) % max(len(data) - bs, 1)
        out = loss(data[order[start:start + bs].sort().values])
        if step % every == 0:
            into_shared = term_gradient_norms(out, shared)
            into_heads = term_gradient_norms(out, heads)
            yield step, {k: (float(out[k].detach()), into_shared[k], into_heads[k]) for k in into_shared}
        opt.zero_grad()
        total_loss(out).backward()
        opt.step()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--ability", default="GiveWay")
    parser.add_argument("--strategies", default="dell,finetune", help="comma-separated")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--every", type=int, default=25)
    parser.add_argument("--seed", type=int, default=1, help="model initialisation and batch order")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = parser.parse_args()
    if args.steps < 1 or args.every < 1:
        parser.error("--steps and --every must be >= 1")
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config).override(args.set)
    data = open_tasks(cfg, [args.ability])[args.ability]
    print("| step | strategy | term | value | grad into shared perception | grad into the rest |")
    print("|---|---|---|---|---|---|")
    for name in args.strategies.split(","):
        for step, terms in rows(cfg, data, name.strip(), args.steps, args.every, args.seed):
            for term, (value, shared, rest) in terms.items():
                print(f"| {step} | {name} | {term} | {value:.4f} | {shared:.3f} | {rest:.3f} |", flush=True)
