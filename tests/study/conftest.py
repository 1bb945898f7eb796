"""A tiny study: the ``tiny`` config with its data in a temporary directory, collected once, and
its finetune run of seed 0 (the reference of the fault drills)."""

import pytest
import yaml

from dell_rl.study.config import config_path


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory):
    """Path of a copy of configs/tiny.yaml whose task storages live in a temporary directory
    (collected by this fixture, once per session)."""
    from dell_rl.collectors import collect_task
    from dell_rl.study.config import load_config

    root = tmp_path_factory.mktemp("tiny_study")
    values = yaml.safe_load(config_path("tiny").read_text())
    values["data"]["dir"] = str(root / "data")
    path = root / "tiny.yaml"
    path.write_text(yaml.safe_dump(values))
    cfg = load_config(path)
    for ability in cfg.abilities:
        collect_task(ability, cfg.data.frames(ability), cfg.data_dir, workers=1, seed=cfg.data.seed,
                     env_config=cfg.data.env, perturbation=cfg.data.perturbation, progress=False)
    return path


@pytest.fixture(scope="session")
def finetune_run(tiny_config, tmp_path_factory):
    """``(run_dir, results)`` of an uninterrupted finetune run of seed 0 on the tiny study."""
    from dell_rl.study.protocol import run_lifelong

    out = tmp_path_factory.mktemp("runs") / "finetune"
    return out, run_lifelong(tiny_config, "finetune", 0, out, progress=False)
