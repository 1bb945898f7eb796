"""`dell task`: one ability as a first task on the tiny config, `--set` overrides, read-back."""

import json

import pytest

from dell_rl.cli import main
from dell_rl.data.storage import TaskStorage
from dell_rl.study.config import load_config


def test_task_trains_evaluates_and_reads_back(tiny_config, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["task", "--config", str(tiny_config), "--ability", "Merge", "--set", "train.epochs=1",
            "--routes", "1", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    row = json.loads((out / "results.json").read_text())
    frames = len(TaskStorage.open(load_config(tiny_config).data_dir / "Merge"))
    assert row["config"]["train"]["epochs"] == 1 and row["routes"] == 1
    assert row["frames_seen"] == 2 * frames  # one aux epoch and one main epoch
    assert 0.0 <= row["success_rate"] <= 100.0 and (out / "eval.json").exists()
    assert "SR" in capsys.readouterr().out
    # the saved model drives the same route the same way again (`dell eval --run`)
    again = tmp_path / "again.json"
    assert main(["eval", "--run", str(out), "--abilities", "Merge", "--routes-per-ability", "1",
                 "--out", str(again), "--no-progress"]) == 0
    replay = json.loads(again.read_text())
    first = json.loads((out / "eval.json").read_text())
    assert replay["summary"]["driving_score"] == first["summary"]["driving_score"]
    assert main(["eval", "--run", str(tmp_path), "--no-progress"]) == 2  # not a run directory
    stamp = (out / "results.json").stat().st_mtime_ns
    assert main(args) == 0  # finished: read back, not redone
    assert (out / "results.json").stat().st_mtime_ns == stamp
    # the same directory with another config is refused, not read back
    other = [a if a != "train.epochs=1" else "train.epochs=2" for a in args]
    assert main(other) == 2
    assert "another config" in capsys.readouterr().err


def test_set_errors_name_the_key(tiny_config, tmp_path, capsys):
    base = ["task", "--config", str(tiny_config), "--ability", "Merge", "--out", str(tmp_path / "r")]
    assert main(base + ["--set", "model.no_such_key=1"]) == 2
    assert "no_such_key" in capsys.readouterr().err
    assert main(base + ["--set", "train.epochs"]) == 2
    assert "SECTION.KEY=VALUE" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_override_reaches_nested_sections(tiny_config):
    cfg = load_config(tiny_config).override(["train.refit.max_points=77", "model.smooth_l1_beta=0"])
    assert cfg.train.refit.max_points == 77 and cfg.model.smooth_l1_beta == 0.0
    with pytest.raises(ValueError, match="not a section"):
        cfg.override(["abilities.first=Merge"])


def test_a_directory_that_is_not_a_run_is_refused_not_cleared(tiny_config, tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["task", "--config", str(tiny_config), "--ability", "Merge", "--out", str(tmp_path),
                 "--no-progress"]) == 2
    assert "not a run directory" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_a_run_directory_another_run_is_writing_is_refused_not_cleared(tiny_config, tmp_path, capsys):
    """Two ``dell task`` runs with one ``--out``: the second would clear the first's directory
    as an interrupted run and overwrite its checkpoint and results; it is refused instead."""
    from dell_rl.data.atomic import directory_lock

    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "logs" / "metrics.csv").write_text("step,loss\n")
    with directory_lock(out):  # the first run, still going
        assert main(["task", "--config", str(tiny_config), "--ability", "Merge", "--out", str(out),
                     "--no-progress"]) == 2
    assert "another process is writing" in capsys.readouterr().err
    assert (out / "logs" / "metrics.csv").read_text() == "step,loss\n"


def test_task_table_lists_every_run_under_a_directory(tmp_path):
    from dell_rl.study.single_task import task_summary, task_table

    with pytest.raises(ValueError, match="no dell task results.json"):
        task_table(tmp_path)
    for strategy, seed, sr in (("finetune", 1, 50.0), ("dell", 0, 84.0), ("finetune", 0, 56.0)):
        run = tmp_path / strategy / "EmgBrake" / f"seed_{seed}"
        run.mkdir(parents=True)
        (run / "results.json").write_text(json.dumps({
            "ability": "EmgBrake", "strategy": strategy, "seed": seed, "routes": 50, "success_rate": sr,
            "driving_score": 70.0, "infraction_counts": {"timeout": 2}, "expert_frames": 100,
            "dagger_frames": 40, "frames_seen": 1400, "train_wall_time_s": 12.0, "eval_wall_time_s": 3.0,
            "config": {"train": {"epochs_aux": 0, "epochs": 10}, "eval": {"seed": 1}}}))
    lines = task_table(tmp_path).splitlines()
    assert len(lines) == 5 and lines[0].startswith("| ability | strategy | seed | eval seed")
    assert [line.split(" | ")[1:3] for line in lines[2:]] == [["dell", "0"], ["finetune", "0"], ["finetune", "1"]]
    assert "| 84.0 | 70.0 | timeout 2 | 100 | 40 | 1400 | 10 | 12 | 3 |" in lines[2]
    summary = task_summary(tmp_path).splitlines()
    assert summary[2:] == ["| EmgBrake | dell | 0 | 84 | 84.0 | 50 |", "| EmgBrake | finetune | 0, 1 | 56, 50 | 53.0 | 100 |"]


def test_task_summary_joins_directories_and_puts_the_ceiling_beside(tmp_path):
    from dell_rl.study.single_task import task_summary

    for root, seed, sr in (("a", 1, 90.0), ("b", 2, 80.0)):
        run = tmp_path / root / "Merge" / f"seed_{seed}"
        run.mkdir(parents=True)
        (run / "results.json").write_text(json.dumps(
            {"ability": "Merge", "strategy": "finetune", "seed": seed, "routes": 50, "success_rate": sr}))
    ceiling = tmp_path / "expert_plan.json"
    ceiling.write_text(json.dumps({"summary": {"ability_success_rate": {"Merge": 98.0}}}))
    lines = task_summary([tmp_path / "a", tmp_path / "b"], ceiling).splitlines()
    assert lines[0].endswith("| routes | ceiling SR % |")
    assert lines[2] == "| Merge | finetune | 1, 2 | 90, 80 | 85.0 | 100 | 98 |"
    ceiling.write_text("{}")
    with pytest.raises(ValueError, match="expert_plan.json is not a `dell eval --out` summary"):
        task_summary(tmp_path / "a", ceiling)


def test_task_summary_reads_another_evaluation_of_each_run(tmp_path):
    from dell_rl.study.single_task import task_summary

    for seed, sr, again in ((1, 90.0, 84.0), (2, 80.0, 78.0)):
        run = tmp_path / "Merge" / f"seed_{seed}"
        run.mkdir(parents=True)
        (run / "results.json").write_text(json.dumps(
            {"ability": "Merge", "strategy": "finetune", "seed": seed, "routes": 50, "success_rate": sr}))
        (run / "eval_seed2.json").write_text(json.dumps({"summary": {
            "ability_success_rate": {"Merge": again}, "ability_num_routes": {"Merge": 40}}}))
    lines = task_summary(tmp_path, evaluation="eval_seed2.json").splitlines()
    assert lines[2] == "| Merge | finetune | 1, 2 | 84, 78 | 81.0 | 80 |"
    with pytest.raises(ValueError, match=r"seed_1 has no eval_seed3.json; write it with `dell eval --run"):
        task_summary(tmp_path, evaluation="eval_seed3.json")
    (tmp_path / "Merge" / "seed_1" / "eval_seed2.json").write_text(json.dumps({"summary": {
        "ability_success_rate": {"TSign": 90.0}, "ability_num_routes": {"TSign": 50}}}))
    with pytest.raises(ValueError, match="evaluates TSign, not Merge; rerun it with --abilities Merge"):
        task_summary(tmp_path, evaluation="eval_seed2.json")
