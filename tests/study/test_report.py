"""The study report: loading runs, Student-t intervals, tables and plots from hand-made runs."""

import json
import math
import re

import numpy as np
import pytest

from dell_rl.lifelong.metrics import lifelong_metrics, summary
from dell_rl.study import comparison_table, find_runs, load_results, mean_ci, write_report
from dell_rl.study.report import comparison_notes

ABILITIES = ["EmgBrake", "TSign", "Merge", "Overtake", "GiveWay"]


def fake_results(strategy, seed, shift=0.0, joint=False, ks=False, artifacts=None):
    """A results dict in the protocol runner's schema, with numbers that depend on ``shift``."""
    n = len(ABILITIES)
    rows = 1 if joint else n
    sr = [[min(100.0, 20.0 + 10.0 * j + 5.0 * i + shift) for j in range(n)] for i in range(rows)]
    stages = []
    for i in range(rows):
        stages.append({
            "after_task": "all" if joint else ABILITIES[i], "index": i,
            "driving_score": 60.0 + i + shift, "success_rate": 40.0 + i + shift,
            "multi_ability_success_rate": float(np.mean(sr[i])), "route_completion": 90.0,
            "ability_success_rate": dict(zip(ABILITIES, sr[i], strict=True)),
            "ability_driving_score": dict(zip(ABILITIES, sr[i], strict=True)), "num_routes": 500,
            "knowledge_spaces": {"K_f": 4 + i, "K_t": 6 + 2 * i} if ks else None,
            "train": {"frames_seen": 1000, "wall_time_s": 10.0}, "eval_wall_time_s": 2.0,
        })
    lifelong = ({k: None for k in ("FR", "PFR", "FT", "BT")} if joint else
                {k: v for k, v in lifelong_metrics(sr).items() if not k.endswith("_terms")})
    train_time = {"finetune": 100.0, "dell": 110.0, "joint": 300.0}.get(strategy, 120.0) + seed
    return {
        "strategy": strategy, "config_name": "default", "config": {"train": {"epochs": 1}},
        "seed": seed, "versions": {"dell-rl": "0.1.0", "torch": "x"}, "abilities": ABILITIES,
        "sr_matrix": sr, "ds_matrix": sr, "stages": stages,
        "metrics": {**lifelong, **summary(stages)},
        "cost": {"frames_seen": 5000, "task_frames": 5000, "extra_frames": 0,
                 "data_ratio": 1.0 + 0.1 * seed if strategy == "er" else 1.0,
                 "train_wall_time_s": train_time, "eval_wall_time_s": 10.0,
                 "wall_time_s": train_time + 10.0, "extra_memory_bytes": 0, "params": 1234,
                 "dagger_frames": 0},
        "artifacts": artifacts or {"fks_samples": None, "trajectory_anchors": None},
    }


def write_run(root, name, results):
    d = root / "runs" / name
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps(results))
    return d


@pytest.fixture
def study(tmp_path):
    """finetune × 2 seeds, dell × 2 seeds (seed 0 with artifacts), joint, one ablation."""
    rng = np.random.default_rng(0)
    for seed, shift in [(0, 0.0), (1, 2.0)]:
        write_run(tmp_path, f"finetune-s{seed}", fake_results("finetune", seed, shift))
    d = write_run(tmp_path, "dell-s0", fake_results(
        "dell", 0, 4.0, ks=True,
        artifacts={"fks_samples": "fks_samples.npz", "trajectory_anchors": "trajectory_anchors.npz"}))
    n = 150
    np.savez(d / "fks_samples.npz",
             features=rng.normal(size=(n, 8)).astype(np.float32) + np.repeat(np.arange(5), 30)[:, None],
             ability=np.repeat(np.arange(5), 30).astype(np.int64),
             stage=np.repeat(np.arange(5), 30).astype(np.int64))
    t = np.linspace(0.5, 5.0, 10)
    anchors = {f"stage_{i}": np.stack([np.stack([t * 2, t * k * 0.1], -1) for k in range(-2, 3 + i)])
               .astype(np.float32) for i in range(5)}
    np.savez(d / "trajectory_anchors.npz", **anchors)
    write_run(tmp_path, "dell-s1", fake_results("dell", 1, 6.0, ks=True))
    write_run(tmp_path, "joint-s0", fake_results("joint", 0, 10.0, joint=True))
    write_run(tmp_path, "dell-no-etd-s0", fake_results("dell-no-etd", 0, 1.0, ks=True))
    return tmp_path


def test_mean_ci_known_values():
    mean, half = mean_ci([1.0, 2.0, 3.0])
    assert mean == 2.0
    assert half == pytest.approx(4.302653 * 1.0 / math.sqrt(3), abs=1e-4)
    assert half == pytest.approx(2.484, abs=1e-3)
    assert mean_ci([1.0, None, 2.0, 3.0]) == (mean, half)
    m, h = mean_ci([4.0])
    assert m == 4.0 and math.isnan(h)
    m, h = mean_ci([None, None])
    assert math.isnan(m) and math.isnan(h)
    assert mean_ci([1.0, 2.0, 3.0], confidence=0.99)[1] > half
    with pytest.raises(ValueError, match="confidence"):
        mean_ci([1.0, 2.0], confidence=95)
    with pytest.raises(ValueError, match="finite"):
        mean_ci([1.0, math.nan])


def test_load_and_find(study, tmp_path):
    runs = find_runs(study)
    assert len(runs) == 6 and all(p.name == "results.json" for p in runs)
    r = load_results(study / "runs" / "dell-s0")
    assert r["strategy"] == "dell" and r["run_dir"] == str(study / "runs" / "dell-s0")
    assert load_results(runs[0])["seed"] in (0, 1)


def test_missing_and_invalid_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "nope" / "results.json"))):
        load_results(tmp_path / "nope")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match=re.escape(str(bad / "results.json"))):
        load_results(bad)
    (bad / "results.json").write_text(json.dumps({"strategy": "dell"}))
    with pytest.raises(ValueError, match="lack.*seed"):
        load_results(bad)
    with pytest.raises(FileNotFoundError, match="no run folder"):
        find_runs(tmp_path / "elsewhere")


def test_write_report(study, tmp_path):
    out = write_report(study, tmp_path / "report", title="Test study", machine="x86_64, 2 CPUs",
                       tsne_max_points=120, tsne_perplexity=20.0, tsne_max_iter=250)
    assert out == tmp_path / "report" / "report.md"
    text = out.read_text()
    plots = tmp_path / "report" / "plots"
    for name in ["per_stage.png", "knowledge_spaces.png", "sr_matrix_finetune.png",
                 "sr_matrix_dell.png", "sr_matrix_joint.png", "fks_tsne_dell.png", "anchors_dell.png"]:
        assert (plots / name).is_file() and (plots / name).read_bytes()[:4] == b"\x89PNG", name
        assert f"](plots/{name})" in text
    assert "# Test study" in text and "Machine: x86_64, 2 CPUs." in text
    assert "printed BT" in text and "Reading this report" in text
    # one number by hand: finetune "After task 1" DS is 60 (seed 0) and 62 (seed 1):
    # mean 61, half-width t_{0.975,1} * sd / sqrt(2) = 12.706 * 1.414 / 1.414 = 12.71
    assert "| After task 1 (EmgBrake) | 61.00 ± 12.71 | 41.00 ± 12.71 |" in text
    # finetune FR over its two seeds, recomputed from the SR matrices
    fr = [lifelong_metrics(fake_results("finetune", s, sh)["sr_matrix"])["FR"] for s, sh in [(0, 0), (1, 2)]]
    m, h = mean_ci(fr)
    assert f"{m:.2f} ± {h:.2f}" in text
    # Table 2: joint is the upper bound with — for the lifelong metrics; time relative to finetune
    joint_row = next(line for line in text.splitlines() if line.startswith("| joint (upper bound)"))
    assert joint_row.count("—") == 4 and "×3.00" in joint_row
    dell_row = next(line for line in text.splitlines() if line.startswith("| dell |"))
    ratio = mean_ci([110.0 / 100.0, 111.0 / 101.0])  # same-seed finetune times
    assert f"×{ratio[0]:.2f} ± {ratio[1]:.2f}" in dell_row
    # ablation table holds the baseline, dell and dell-no-etd
    ablation = text.split("## Ablations")[1].split("## Per-strategy")[0]
    assert "| finetune |" in ablation and "| dell |" in ablation and "| dell-no-etd |" in ablation
    # dell seed 1 has no artifacts, seed 0 is used; dell-no-etd has none: said so
    assert "Skipped for dell-no-etd" in text
    assert "seed 0: `../runs/finetune-s0`" in text  # run directories relative to the report
    assert not [p for p in plots.iterdir() if p.suffix != ".png"]  # no temporary files left


def test_missing_artifact_is_reported_with_its_path(tmp_path):
    d = write_run(tmp_path, "dell-s0", fake_results(
        "dell", 0, ks=True, artifacts={"fks_samples": "fks_samples.npz", "trajectory_anchors": None}))
    text = write_report(d, tmp_path / "r").read_text()
    assert f"Skipped for dell: seed 0: {d / 'fks_samples.npz'} missing" in text
    assert "Skipped for dell: no run recorded a trajectory_anchors artifact" in text


def test_seeds_sort_numerically(tmp_path):
    runs = [fake_results("finetune", s) for s in (10, 2)]
    text = write_report(runs, tmp_path / "r").read_text()
    assert "### finetune (2 seed(s): 2, 10)" in text


def test_write_report_skips_absent_data(tmp_path):
    runs = [fake_results("finetune", 0), fake_results("finetune", 1, 1.0)]
    out = write_report(runs, tmp_path / "r")
    text = out.read_text()
    assert "Skipped: no run recorded knowledge_spaces" in text
    assert "Skipped: no DeLL-family runs." in text
    assert "No ablation runs" in text
    assert "(in memory)" in text
    assert not (tmp_path / "r" / "plots" / "knowledge_spaces.png").exists()


def test_duplicate_seed_refused(tmp_path):
    with pytest.raises(ValueError, match="seed 0 appears twice"):
        write_report([fake_results("dell", 0), fake_results("dell", 0)], tmp_path)


def test_comparison_table(study):
    text = comparison_table(find_runs(study))
    lines = text.splitlines()
    assert lines[0].split()[:3] == ["strategy", "seeds", "FR"]
    names = [line.split()[0] for line in lines[1:]]
    assert names == ["finetune", "dell", "dell-no-etd", "joint"]
    joint = lines[-1]
    assert joint.split()[1] == "1" and joint.count("—") == 4
    ds = mean_ci([fake_results("finetune", 0)["metrics"]["avg_driving_score"],
                  fake_results("finetune", 1, 2.0)["metrics"]["avg_driving_score"]])
    assert f"{ds[0]:.2f} ± {ds[1]:.2f}" in lines[1]


def test_config_names_label_groups_only_when_several(tmp_path):
    one = [fake_results("finetune", 0), fake_results("dell-no-ffem", 0)]
    for r in one:
        r["config_name"] = "smoke"
    text = write_report(one, tmp_path / "a").read_text()
    assert "### finetune (1 seed(s): 0)" in text  # a single config: labels stay the strategy
    assert "| dell-no-ffem | ×1.00 | ×1.20 |" in text  # time relative to finetune of the config
    other = fake_results("finetune", 0)
    other["config_name"] = "paper"
    text = write_report([*one, other], tmp_path / "b").read_text()
    assert "### finetune (paper)" in text and "### finetune (smoke)" in text
    assert "| dell-no-ffem (smoke) | ×1.00 | ×1.20 |" in text
    ablation = text.split("## Ablations")[1].split("## Per-strategy")[0]
    assert "| finetune (smoke) |" in ablation and "| dell-no-ffem (smoke) |" in ablation


def _few_routes(routes_per_ability):
    """A finetune run whose FR divides by SRs of 20 % (the demo's 1 of 5 routes): the paper's
    formula gives FR −150."""
    r = fake_results("finetune", 0)
    sr = [[0.0] * 5 for _ in range(5)]
    sr[0][0] = sr[3][3] = 20.0
    sr[4][0], sr[4][3], sr[4][4] = 60.0, 40.0, 40.0
    r["sr_matrix"] = sr
    r["metrics"].update(lifelong_metrics(sr))
    for stage in r["stages"]:
        stage["num_routes"] = 5 * routes_per_ability
    return r


def test_fr_over_too_few_successful_routes_is_withheld_and_explained(tmp_path):
    run = _few_routes(5)
    assert run["metrics"]["FR"] == pytest.approx(-150.0)  # the paper's formula, kept in results
    table = comparison_table([run]).splitlines()
    assert table[1].split()[:4] == ["finetune", "1", "—", "—"]  # FR, PFR withheld
    notes = comparison_notes([run])
    assert "fewer than 3 successful routes" in notes.replace("\n", " ")
    flat = " ".join(notes.split())
    assert "finetune seed 0 FR −150.00 (1 of 5 routes), PFR" in flat
    assert "each SR is over 5 evaluation route(s) per ability after each of 5 stage(s); seeds: finetune 1" in flat
    assert "FT / BT (higher is better)" in flat and "below −100" in flat
    text = write_report([run], tmp_path / "r").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| finetune |"))
    assert row.split(" | ")[4:6] == ["—", "—"]
    assert "- FR / PFR are — where an SR they divide by rests on fewer than 3" in text
    # the same SRs over 50 routes per ability rest on 10 successes: printed as computed
    many = _few_routes(50)
    assert comparison_table([many]).splitlines()[1].split()[2] == "-150.00"
    assert "are — where" not in comparison_notes([many])


def test_notes_say_what_stands_behind_each_number(study):
    flat = " ".join(comparison_notes(find_runs(study)).split())
    assert "finetune: 2 seed(s), SR over 100 evaluation route(s) per ability after each of 5 stage(s)" in flat
    assert "joint: trained on every task at once, one SR row, so no FR / PFR / FT / BT (—)" in flat
    assert "mean ± the 95% Student-t half-width" in flat
    assert all(len(line) <= 100 for line in comparison_notes(find_runs(study)).splitlines())


def test_results_before_min_denominators_are_judged_from_their_sr_matrix():
    run = _few_routes(5)
    for key in ("FR_min_denominator", "PFR_min_denominator"):
        del run["metrics"][key]
    assert comparison_table([run]).splitlines()[1].split()[2] == "—"
