"""DAgger rounds with a trained policy, from a YAML config (``collectors/dagger.yaml``).

The policy of a run (:func:`dell_rl.study.run_policy.load_run`) drives the ability's training
routes with β-mixing; the in-env expert labels every visited state; each round's frames are
appended (``source`` = 1 where the learner drove, ``round``) to a copy of the expert storage
made with room for every round. A thin program over :func:`dell_rl.collectors.collect_dagger`
(``dell lifelong --dagger`` runs the same rounds inside training)::

    python collectors/dagger.py                                  # collectors/dagger.yaml
    python collectors/dagger.py --set run=runs/task-default/finetune/Merge/seed_0 --set rounds=3
"""

import sys
from pathlib import Path

from dell_rl.collectors import collect_dagger, program_config
from dell_rl.data.storage import TaskStorage
from dell_rl.study.run_policy import load_run

HERE = Path(__file__).resolve().parent


def main() -> int:
    cfg = program_config(__doc__.split("\n")[0], HERE / "dagger.yaml")
    run = load_run(cfg["run"])
    env = dict(run["config"].data.env)
    target = Path(cfg["out"]) / cfg["ability"]
    if not (target / "meta.json").exists():
        src = TaskStorage.open(Path(cfg["expert"]) / cfg["ability"])
        src.copy_to(target, capacity=len(src) + cfg["rounds"] * cfg["frames"] + 4096)
    for r in range(cfg["rounds"]):
        beta = cfg["beta"] * cfg["beta_decay"] ** r
        st = collect_dagger(run["policy"], cfg["ability"], cfg["frames"], cfg["out"], beta, per=cfg["per"],
                            workers=cfg["workers"], seed=cfg["seed"], env_config=env,
                            steps_per_batch=cfg["steps_per_batch"])
        info = st.meta["rounds"][-1]
        print(f"round {r} (beta {beta:.3f}): {info['frames']} frames, learner drove "
              f"{info['learner_frames']}, closed-loop success {info['success_rate']}")
    print(f"{cfg['ability']}: {len(st)} frames -> {st.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
