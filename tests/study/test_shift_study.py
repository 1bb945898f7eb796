"""``dell shift-study`` on the tiny study's finetune run: the same routes clean and shifted, the
confounders reach the env, a rerun reads back, bad input is named; the seed-and-route bootstrap."""

import json

import numpy as np
import pytest

from dell_rl.cli import main
from dell_rl.evaluation import evaluate
from dell_rl.study import shift_study
from dell_rl.study.config import load_config
from dell_rl.study.run_policy import load_run
from dell_rl.study.shift_study import SHIFT_UNIT, confounders_at, run_shift_study, summarize_shifts
from dell_rl.study.statistics import seed_route_bootstrap


def test_levels_drive_the_same_routes_and_the_clean_level_is_the_plain_evaluation(finetune_run, tmp_path):
    run_dir, _ = finetune_run
    study = run_shift_study([(None, run_dir)], tmp_path, strengths=[2.0], routes_per_ability=2,
                            abilities=["EmgBrake", "Merge"], progress=False)
    (row,) = study["runs"]
    assert row["label"] == "finetune" and row["abilities"] == ["EmgBrake", "Merge"]
    clean, shifted = row["levels"]
    assert [clean["strength"], shifted["strength"]] == [0.0, 2.0]
    assert shifted["confounders"] == confounders_at(2.0)
    assert [(r["ability"], r["seed"]) for r in clean["routes"]] == [(r["ability"], r["seed"]) for r in shifted["routes"]]
    run = load_run(run_dir)
    plain = evaluate(run["policy"], ["EmgBrake", "Merge"], 2, seed=0,
                     env_config=dict(run["config"].data.env), progress=False)
    assert [r["success"] for r in clean["routes"]] == [r.success for r in plain.records]
    assert clean["success_rate"] == plain.summary["success_rate"]
    (model,) = study["models"]
    assert model["levels"][0]["success_rate"]["mean"] == pytest.approx(clean["success_rate"])
    drop = model["levels"][1]["drop"]["mean"]
    assert drop == pytest.approx(clean["success_rate"] - shifted["success_rate"])
    on_disk = json.loads((tmp_path / shift_study.SUMMARY_FILE).read_text())
    assert on_disk["models"] == study["models"]
    assert "| finetune | 1 (0) | 4 |" in (tmp_path / shift_study.REPORT_FILE).read_text()


def _spy_evaluate(monkeypatch, key=None):
    """The env config of every evaluation the study runs (or its ``key`` entry)."""
    calls = []
    real = shift_study.evaluate

    def spy(policy, abilities, routes, **kw):
        calls.append(kw["env_config"] if key is None else kw["env_config"][key])
        return real(policy, abilities, routes, **kw)

    monkeypatch.setattr(shift_study, "evaluate", spy)
    return calls


def test_each_level_hands_its_confounders_to_the_env_and_a_rerun_reads_back(finetune_run, tmp_path, monkeypatch):
    run_dir, _ = finetune_run
    calls = _spy_evaluate(monkeypatch, "confounders")
    kw = {"strengths": [0.5, 3.0], "routes_per_ability": 1, "abilities": ["EmgBrake"], "progress": False}
    first = run_shift_study([("base", run_dir)], tmp_path, **kw)
    assert calls == [confounders_at(0.0), confounders_at(0.5), confounders_at(3.0)]
    assert calls[2]["object_dropout"] == pytest.approx(0.3) and calls[2]["bev_noise"] == pytest.approx(0.3)
    again = run_shift_study([("renamed", run_dir)], tmp_path, **kw)  # read back; the label is the caller's
    assert len(calls) == 3
    assert again["models"][0]["label"] == "renamed" and again["runs"][0]["levels"] == first["runs"][0]["levels"]
    run_shift_study([("base", run_dir)], tmp_path, **{**kw, "routes_per_ability": 2})  # other settings
    assert len(calls) == 6


def test_a_run_that_trained_on_is_evaluated_again(finetune_run, tmp_path, monkeypatch):
    import shutil

    import torch

    run_dir = tmp_path / "run"
    shutil.copytree(finetune_run[0], run_dir)
    calls = _spy_evaluate(monkeypatch, "confounders")
    kw = {"strengths": [1.0], "routes_per_ability": 1, "abilities": ["EmgBrake"], "progress": False}
    run_shift_study([(None, run_dir)], tmp_path / "out", **kw)
    run_shift_study([(None, run_dir)], tmp_path / "out", **kw)
    assert len(calls) == 2
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    torch.save({**ckpt, "progress_note": 1}, run_dir / "checkpoint.pt")  # other bytes, same weights
    run_shift_study([(None, run_dir)], tmp_path / "out", **kw)
    assert len(calls) == 4


def test_the_command_with_one_confounder(finetune_run, tmp_path, capsys):
    out = tmp_path / "study"
    argv = ["shift-study", f"base={finetune_run[0]}", "--unit", '{"bev_noise": 0.2}', "--strengths", "1",
            "--routes-per-ability", "1", "--abilities", "EmgBrake", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    assert "| base | 1 (0) | 1 |" in capsys.readouterr().out
    study = json.loads((out / shift_study.SUMMARY_FILE).read_text())
    assert study["settings"]["unit"] == {"bev_noise": 0.2}
    assert study["runs"][0]["levels"][1]["confounders"] == {"bev_noise": 0.2}


def test_a_run_trained_with_confounders_is_refused(finetune_run, tiny_config, tmp_path, monkeypatch):
    run_dir, _ = finetune_run
    noisy = load_config(tiny_config).override(["data.env.confounders={bev_noise: 0.05}"])
    real = load_run(run_dir)
    monkeypatch.setattr(shift_study, "load_run", lambda d: {**real, "config": noisy})
    with pytest.raises(ValueError, match="trained with confounders on"):
        run_shift_study([(None, run_dir)], tmp_path, routes_per_ability=1, abilities=["EmgBrake"], progress=False)
    assert not (tmp_path / shift_study.SUMMARY_FILE).exists()


def test_bad_input_is_named(tmp_path, capsys):
    for s in (-1.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="strength"):
            confounders_at(s)
    with pytest.raises(ValueError, match="unknown confounders.*known: bev_noise"):
        confounders_at(1.0, {"fog": 1.0})
    with pytest.raises(ValueError, match="must be >= 0"):
        confounders_at(1.0, {"bev_noise": -0.1})
    with pytest.raises(ValueError, match="strength 0 is the clean"):
        run_shift_study([(None, tmp_path)], tmp_path / "out", strengths=[0.0, 1.0])
    with pytest.raises(ValueError, match="at least one run"):
        run_shift_study([], tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="results.json does not exist"):
        shift_study.trained_abilities(tmp_path)
    (tmp_path / "results.json").write_text(json.dumps({"strategy": "finetune"}))
    with pytest.raises(ValueError, match="names no abilities"):
        shift_study.trained_abilities(tmp_path)
    assert main(["shift-study", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "checkpoint.pt does not exist" in capsys.readouterr().err
    for argv in (["=x"], ["x", "--strengths", "a,b"], ["x", "--strengths", "0"], ["x", "--unit", "[1]"],
                 ["x", "--unit", '{"bev_noise": "high"}']):
        with pytest.raises(SystemExit):
            main(["shift-study", *argv, "--out", str(tmp_path / "o")])
    assert SHIFT_UNIT == {"bev_noise": 0.1, "object_noise": 0.5, "object_dropout": 0.1, "position_jitter": 0.5}


def _row(label, seed, successes):
    routes = [{"ability": "EmgBrake", "seed": i, "success": s} for i, s in enumerate(successes[0])]
    levels = [{"strength": float(i), "success_rate": 100.0 * float(np.mean(s)),
               "routes": [{**r, "success": bool(v)} for r, v in zip(routes, s, strict=True)]}
              for i, s in enumerate(successes)]
    return {"label": label, "seed": seed, "abilities": ["EmgBrake"], "levels": levels}


def test_summary_pairs_the_routes_and_refuses_runs_of_one_label_on_other_routes():
    rows = [_row("m", 1, [[1, 1, 0, 1], [0, 1, 0, 1]]), _row("m", 2, [[1, 1, 1, 1], [1, 1, 1, 0]])]
    (m,) = summarize_shifts(rows)
    assert m["runs"] == 2 and m["routes_per_run"] == 4 and m["seeds"] == [1, 2]
    assert m["levels"][0]["success_rate"]["mean"] == pytest.approx(87.5)
    assert m["levels"][1]["success_rate"]["mean"] == pytest.approx(62.5)
    drop = m["levels"][1]["drop"]
    assert drop["mean"] == pytest.approx(25.0) and drop["low"] <= 25.0 <= drop["high"]
    assert "drop_vs_reference" not in m["levels"][1]
    robust = _row("r", 1, [[1, 1, 0, 1], [1, 1, 0, 1]])
    _, r = summarize_shifts([*rows, robust])
    vs = r["levels"][1]["drop_vs_reference"]
    assert vs["reference"] == "m" and vs["mean"] == pytest.approx(-25.0) and vs["low"] <= -25.0 <= vs["high"]
    other = _row("m", 3, [[1, 1, 1], [1, 1, 1]])
    with pytest.raises(ValueError, match="drove different routes"):
        summarize_shifts([*rows, other])


def test_seed_route_bootstrap_covers_seeds_and_routes():
    same = seed_route_bootstrap([[1.0] * 5, [1.0] * 7])
    assert same == (1.0, 1.0, 1.0)
    rng = np.random.default_rng(0)
    one = seed_route_bootstrap([rng.random(50)])
    many = seed_route_bootstrap([rng.random(50) + shift for shift in (0.0, 0.5, 1.0)])
    assert one[1] < one[0] < one[2] and many[1] < many[0] < many[2]
    # seeds that disagree widen the interval beyond what the routes alone give
    assert many[2] - many[1] > one[2] - one[1]
    assert seed_route_bootstrap([[0.0, 1.0]], seed=3) == seed_route_bootstrap([[0.0, 1.0]], seed=3)
    for bad in ([], [[]], [[float("nan")]]):
        with pytest.raises(ValueError):
            seed_route_bootstrap(bad)


def _cue_trained(run_dir, tiny_config, monkeypatch, **cue):
    """The tiny run as if trained with the brake cue (its weights are the cue-free ones)."""
    config = load_config(tiny_config).override(
        [f"data.env.confounders={json.dumps({'brake_cue': True, **cue})}"])
    real = load_run(run_dir)
    monkeypatch.setattr(shift_study, "load_run", lambda d: {**real, "config": config})
    return config


def test_the_cue_levels_light_the_cue_from_the_expert_at_random_and_not_at_all(finetune_run, tmp_path, monkeypatch):
    run_dir, _ = finetune_run
    calls = _spy_evaluate(monkeypatch)
    study = run_shift_study([("control", run_dir)], tmp_path, cue=True, routes_per_ability=2,
                            abilities=["EmgBrake"], progress=False)
    assert [(c["confounders"]["brake_cue"], c["expert_labels"]) for c in calls] == [(True, True), (True, False),
                                                                                    (False, False)]
    assert all(c["confounders"]["brake_cue_rate"] == 0.15 for c in calls)
    (row,) = study["runs"]
    assert [lv["name"] for lv in row["levels"]] == [name for name, _, _ in shift_study.CUE_LEVELS]
    assert len({tuple((r["ability"], r["seed"]) for r in lv["routes"]) for lv in row["levels"]}) == 1
    assert study["settings"] == {"cue": True, "routes_per_ability": 2, "seed": 0, "abilities": ["EmgBrake"]}
    table = (tmp_path / shift_study.REPORT_FILE).read_text()
    assert "| model | runs (seeds) | routes a run | SR with the expert's cue | SR with a random cue |" in table
    assert "brake cue lit exactly when the expert brakes" in table


def test_a_cue_trained_run_is_studied_with_its_own_cue_and_refused_by_the_shift_study(
        finetune_run, tiny_config, tmp_path, monkeypatch):
    run_dir, _ = finetune_run
    config = _cue_trained(run_dir, tiny_config, monkeypatch, brake_cue_threshold=2.0, brake_cue_rate=0.4)
    with pytest.raises(ValueError, match=r"trained with confounders on .*\(or study its brake cue: --cue\)"):
        run_shift_study([(None, run_dir)], tmp_path / "shift", routes_per_ability=1, abilities=["EmgBrake"],
                        progress=False)
    calls = _spy_evaluate(monkeypatch)
    study = run_shift_study([(None, run_dir)], tmp_path / "cue", cue=True, routes_per_ability=2,
                            abilities=["EmgBrake"], progress=False)
    assert all(c["confounders"]["brake_cue_threshold"] == 2.0 and c["confounders"]["brake_cue_rate"] == 0.4
               for c in calls)
    # the random-cue level is the evaluation the run's own config gets (what `dell task` reports)
    run = load_run(run_dir)
    plain = evaluate(run["policy"], ["EmgBrake"], 2, seed=0, env_config=dict(config.data.env), progress=False)
    random_level = study["runs"][0]["levels"][1]
    assert [r["success"] for r in random_level["routes"]] == [r.success for r in plain.records]
    noisy = load_config(tiny_config).override(["data.env.confounders={brake_cue: true, bev_noise: 0.05}"])
    monkeypatch.setattr(shift_study, "load_run", lambda d: {**run, "config": noisy})
    with pytest.raises(ValueError, match="trained with confounders on"):
        run_shift_study([(None, run_dir)], tmp_path / "cue2", cue=True, routes_per_ability=1,
                        abilities=["EmgBrake"], progress=False)


def test_the_cue_command_takes_no_strengths(finetune_run, tmp_path, capsys):
    for extra in (["--strengths", "1"], ["--unit", '{"bev_noise": 0.1}']):
        assert main(["shift-study", str(finetune_run[0]), "--cue", *extra, "--out", str(tmp_path / "o")]) == 2
        assert "takes no --strengths or --unit" in capsys.readouterr().err
    with pytest.raises(ValueError, match="brake cue is not a strength"):
        confounders_at(1.0, {"brake_cue": 1.0})
