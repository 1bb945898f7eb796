"""Expert rollouts into per-task storages, from a YAML config (``collectors/expert.yaml``).

A thin program over :func:`dell_rl.collectors.collect_task`, the function ``dell collect`` runs::

    python collectors/expert.py                          # collectors/expert.yaml
    python collectors/expert.py --config my.yaml         # your copy of it
    python collectors/expert.py out=data/mine workers=1  # KEY=VALUE overrides (values as YAML)
"""

import argparse
import sys
from pathlib import Path

import yaml

from dell_rl.collectors import collect_task, task_frames

HERE = Path(__file__).resolve().parent


def load(path: Path, overrides: list[str]) -> dict:
    cfg = yaml.safe_load(path.read_text()) or {}
    for text in overrides:
        key, sep, value = text.partition("=")
        if not sep or key not in cfg:
            sys.exit(f"{text!r}: write KEY=VALUE with a key of {path} ({', '.join(cfg)})")
        cfg[key] = yaml.safe_load(value)
    return cfg


def parse_config(doc: str, default: Path) -> dict:
    """The program's config: ``--config`` (default ``default``) with the command line's KEY=VALUE overrides."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("--config", type=Path, default=default)
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    args = p.parse_args()
    return load(args.config, args.overrides)


def main() -> int:
    cfg = parse_config(__doc__, HERE / "expert.yaml")
    for ability in cfg["abilities"]:
        frames = cfg["frames"] or max(cfg["min_frames"], task_frames(ability, cfg["scale"]))
        st = collect_task(ability, frames, cfg["out"], workers=cfg["workers"], seed=cfg["seed"],
                          resume=cfg["resume"], env_config=cfg["env"],
                          steps_per_batch=cfg["steps_per_batch"], envs_per_worker=cfg["envs_per_worker"])
        print(f"{ability}: {len(st)} frames, {st.meta['episodes']} episodes -> {st.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
