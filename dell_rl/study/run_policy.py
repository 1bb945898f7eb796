"""The driving policy a run trained, rebuilt from its checkpoint: ``dell eval --run RUN_DIR``.

Works for a lifelong run (``dell lifelong``: the latest ``checkpoint.pt``, i.e. after the last
finished epoch) and a single-task run (``dell task``: the model after its task). The model is
rebuilt from the checkpoint's config and strategy (anchor tables with their sizes, PackNet
masks and the like come from the strategy's state) and wrapped by the strategy's
``eval_policy``, exactly as the run evaluated it.

Example:
    >>> from dell_rl.study.run_policy import policy_from_run
    >>> policy = policy_from_run("runs/default/dell/seed_0")  # doctest: +SKIP
    >>> from dell_rl.evaluation import evaluate
    >>> evaluate(policy, ["Merge"], 5).summary["success_rate"]  # doctest: +SKIP
    60.0
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dell_rl.lifelong import make_strategy
from dell_rl.study.config import StudyConfig
from dell_rl.study.protocol import model_for
from dell_rl.trainers import CHECKPOINT_FILE, CheckpointError, load_checkpoint

__all__ = ["load_run", "policy_from_run"]


def load_run(run_dir: str | Path) -> dict[str, Any]:
    """``{"config", "strategy", "seed", "model", "policy", "progress"}`` of a run directory's
    checkpoint (``progress``: the study state, ``None`` for a single-task run)."""
    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.exists():
        raise CheckpointError(f"{path} does not exist: give the directory of a `dell lifelong` or "
                              "`dell task` run")
    ckpt = load_checkpoint(path)
    missing = [k for k in ("config", "strategy", "seed", "trainer") if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path} is not a run checkpoint (no {', '.join(missing)})")
    cfg = StudyConfig.from_dict(ckpt["config"], name=ckpt.get("config_name") or "run")
    strategy = make_strategy(ckpt["strategy"], cfg.strategy_config(ckpt["strategy"]))
    model = model_for(cfg, strategy, int(ckpt["seed"]))
    strategy.setup(model)
    model.load_state_dict(ckpt["trainer"]["model"])
    strategy.load_state_dict(ckpt["trainer"]["strategy"])
    model = model.cpu().eval()
    return {"config": cfg, "strategy": ckpt["strategy"], "seed": int(ckpt["seed"]), "model": model,
            "policy": strategy.eval_policy(model), "progress": ckpt.get("study")}


def policy_from_run(run_dir: str | Path):
    """The strategy's evaluation policy around the run's trained model (module docstring)."""
    return load_run(run_dir)["policy"]
