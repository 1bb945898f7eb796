"""Expert rollouts into per-task storages, from a YAML config (``collectors/expert.yaml``).

A thin program over :func:`dell_rl.collectors.collect_task`, the function ``dell collect`` runs::

    python collectors/expert.py                          # collectors/expert.yaml
    python collectors/expert.py --config my.yaml         # your copy of it
    python collectors/expert.py --set out=data/mine --set workers=1  # overrides, as `dell --set`
"""

import sys
from pathlib import Path

from dell_rl.collectors import collect_task, program_config, task_frames

HERE = Path(__file__).resolve().parent


def main() -> int:
    cfg = program_config(__doc__.split("\n")[0], HERE / "expert.yaml")
    for ability in cfg["abilities"]:
        frames = cfg["frames"] or max(cfg["min_frames"], task_frames(ability, cfg["scale"]))
        st = collect_task(ability, frames, cfg["out"], workers=cfg["workers"], seed=cfg["seed"],
                          resume=cfg["resume"], env_config=cfg["env"],
                          steps_per_batch=cfg["steps_per_batch"], envs_per_worker=cfg["envs_per_worker"])
        print(f"{ability}: {len(st)} frames, {st.meta['episodes']} episodes -> {st.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
