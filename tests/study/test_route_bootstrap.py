"""The seed-and-route bootstrap of the lifelong metrics, on the tiny study's finetune run."""

import shutil

import numpy as np
import pytest

from dell_rl.lifelong.metrics import lifelong_metrics
from dell_rl.study.report import write_report
from dell_rl.study.results import group_runs, load_results
from dell_rl.study.route_bootstrap import METRICS, _metrics, replicate_metrics, run_routes


def test_the_run_routes_give_back_the_recorded_matrix_and_metrics(finetune_run):
    run_dir, _ = finetune_run
    res = load_results(run_dir)
    success, ds, ability = run_routes(res)
    n = len(res["abilities"])
    assert success.shape == ds.shape and success.shape[0] == n and ability.shape == (success.shape[1],)
    values = _metrics(success, ds, ability, n)
    sr = np.stack([100.0 * success[:, ability == a].mean(1) for a in range(n)], 1)
    np.testing.assert_allclose(sr, res["sr_matrix"])
    for key in ("FT", "BT", "avg_driving_score", "avg_success_rate", "avg_multi_ability_success_rate"):
        assert values[key] == pytest.approx(res["metrics"][key]), key
    assert values["FR"] == lifelong_metrics(res["sr_matrix"])["FR"]


def test_outcomes_that_never_vary_give_a_point_and_varied_ones_an_interval():
    stages, routes = 3, 6
    ability = np.repeat(np.arange(3), 2)
    solid = np.ones((stages, routes), bool)
    reps = replicate_metrics([(solid, solid * 100.0, ability)] * 2, n_boot=50)
    assert set(reps) == set(METRICS)
    assert np.all(reps["FT"] == 100.0) and np.all(reps["FR"] == 0.0)
    rng = np.random.default_rng(0)
    mixed = [(rng.random((stages, routes)) < 0.6, rng.random((stages, routes)) * 100, ability) for _ in range(3)]
    ft = replicate_metrics(mixed, n_boot=300)["FT"]
    assert ft.std() > 0 and np.isfinite(ft).all()
    assert np.array_equal(ft, replicate_metrics(mixed, n_boot=300)["FT"])  # seeded
    with pytest.raises(ValueError):
        replicate_metrics([], n_boot=10)


def test_the_report_prints_the_intervals_and_names_a_run_without_its_routes(finetune_run, tmp_path):
    run_dir, _ = finetune_run
    text = write_report([run_dir], tmp_path / "report").read_text()
    section = text.split("## Intervals over seeds and routes")[1].split("\n## ")[0]
    row = next(line for line in section.splitlines() if line.startswith("| finetune |"))
    (group,) = group_runs([load_results(run_dir)])
    ft = float(np.mean([r["metrics"]["FT"] for r in group.runs]))
    cell = row.split("|")[4].strip()  # Method, FR, PFR, FT
    mean, interval = cell.split(" [")
    low, high = (float(v.replace("−", "-")) for v in interval.rstrip("]").split(", "))
    assert float(mean) == pytest.approx(ft, abs=0.005) and low <= ft <= high
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / "eval" / "stage_1.json").unlink()
    text = write_report([copy], tmp_path / "report2").read_text()
    assert "left out: finetune:" in text and "stage_1.json is missing or unreadable" in text
