"""The DAgger-vs-plain study on the tiny config: equal expert-labelled frames in both arms."""

import json

import pytest
import yaml

from dell_rl.data.storage import TaskStorage
from dell_rl.study.config import load_config
from dell_rl.study.dagger_study import SUMMARY_FILE, extra_seed, run_dagger_study


@pytest.fixture(scope="module")
def study(tiny_config, tmp_path_factory):
    values = yaml.safe_load(tiny_config.read_text())
    values["dagger"] = {"rounds": 1, "frames": 40, "beta": 0.5}
    path = tmp_path_factory.mktemp("dagger_cfg") / "tiny-dagger.yaml"
    path.write_text(yaml.safe_dump(values))
    out = tmp_path_factory.mktemp("dagger_study")
    summary = run_dagger_study(path, 1, out, abilities=["Merge"], progress=False)
    return load_config(path), out, summary


def test_both_arms_see_the_same_number_of_expert_labelled_frames(study):
    cfg, out, summary = study
    (dagger,) = [r for r in summary["runs"] if r["arm"] == "dagger"]
    (plain,) = [r for r in summary["runs"] if r["arm"] == "plain"]
    expert = len(TaskStorage.open(cfg.data_dir / "Merge"))
    assert dagger["expert_frames"] == expert and dagger["dagger_frames"] >= 40
    assert plain["dagger_frames"] == 0
    assert plain["expert_frames"] == expert + dagger["dagger_frames"]
    # the DAgger frames join after the first main epoch; the plain arm has its extra frames throughout
    epochs = cfg.train.epochs_aux + cfg.train.epochs
    assert plain["frames_seen"] == epochs * plain["expert_frames"]
    assert dagger["frames_seen"] == epochs * expert + dagger["dagger_frames"]
    # the extra expert frames come from routes neither the dataset nor the DAgger round drove
    extra = TaskStorage.open(out / "extra" / "Merge")
    assert extra.meta["rounds"][0]["seed"] == extra_seed(cfg.data.seed)
    dataset = TaskStorage.open(cfg.data_dir / "Merge")
    rounds = TaskStorage.open(out / "dagger" / "Merge" / "seed_0" / "dagger" / "Merge")
    assert not set(extra.episode_ids) & (set(dataset.episode_ids) | set(rounds.episode_ids))


def test_summary_table_and_resume(study):
    cfg, out, summary = study
    (entry,) = summary["comparison"]
    assert entry["ability"] == "Merge" and summary["routes"] == cfg.eval.routes_per_ability
    for arm in ("dagger", "plain"):
        assert 0.0 <= entry[arm]["success_rate"] <= 100.0
        assert (out / arm / "Merge" / "seed_0" / "eval.json").exists()
    assert json.loads((out / SUMMARY_FILE).read_text())["comparison"] == summary["comparison"]
    assert "| Merge |" in (out / "dagger_study.md").read_text()
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/Merge/seed_0/results.json")}
    again = run_dagger_study(cfg, 1, out, abilities=["Merge"], progress=False)
    assert again["comparison"] == summary["comparison"]  # finished runs are read back, not redone
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_bad_input_is_named(study, tiny_config, tmp_path):
    cfg = study[0]
    with pytest.raises(ValueError, match="unknown abilities"):
        run_dagger_study(cfg, 1, tmp_path, abilities=["Parking"], progress=False)
    with pytest.raises(ValueError, match="joint"):
        run_dagger_study(cfg, 1, tmp_path, strategy="joint", progress=False)
    with pytest.raises(ValueError, match="needs at least 3 main-stage epochs"):
        run_dagger_study(tiny_config, 1, tmp_path, progress=False)  # tiny: 2 rounds, 2 epochs
