"""The whole lifelong protocol on the tiny config: two strategies, resume after SIGKILL (during
training, the closed-loop evaluation and a DPMM refit), bad input."""

import json

import numpy as np
import pytest
from kill_helpers import dell_killed, strip_timings

from dell_rl.data.safe_load import load_tensors
from dell_rl.data.storage import StorageError
from dell_rl.study.config import load_config
from dell_rl.study.protocol import run_lifelong
from dell_rl.trainers.checkpoint import CheckpointError, load_checkpoint


def _lifelong_args(config, strategy, out):
    return ["lifelong", "--config", str(config), "--strategy", strategy, "--seed", "0", "--out",
            str(out), "--no-progress"]


def test_finetune_runs_the_protocol(finetune_run, tiny_config):
    out, res = finetune_run
    cfg = load_config(tiny_config)
    n = len(cfg.abilities)
    assert res["strategy"] == "finetune" and res["seed"] == 0
    assert len(res["sr_matrix"]) == n and all(len(r) == n for r in res["sr_matrix"])
    assert [s["after_task"] for s in res["stages"]] == list(cfg.abilities)
    assert set(res["metrics"]) >= {"FR", "PFR", "FT", "BT", "avg_driving_score", "avg_success_rate",
                                   "avg_multi_ability_success_rate"}
    # every stage evaluated every ability on the fixed routes
    for s in res["stages"]:
        assert s["num_routes"] == n * cfg.eval.routes_per_ability
        assert s["knowledge_spaces"] is None  # the baseline has none
    # task 1 trains two stages (aux, main), later tasks one; frames seen add up
    epochs = [cfg.train.epochs_aux + cfg.train.epochs] + [cfg.train.epochs] * (n - 1)
    sizes = [json.loads((cfg.data_dir / a / "meta.json").read_text())["frames"] for a in cfg.abilities]
    assert res["cost"]["frames_seen"] == sum(e * f for e, f in zip(epochs, sizes, strict=True))
    assert res["cost"]["data_ratio"] == pytest.approx(1.0)
    # forgetting probes: each stage measures every ability learned so far against its own task
    for i, s in enumerate(res["stages"]):
        assert list(s["probes"]) == list(cfg.abilities[:i + 1])
        assert s["probes"][cfg.abilities[i]] == {"plan_change_m": 0.0, "speed_change_ms": 0.0,
                                                 "choice_changed": 0.0}
    assert res["stages"][1]["probes"][cfg.abilities[0]]["plan_change_m"] > 0  # fine-tuning moved it
    # what each stage trains: task 1 the whole model, later tasks the heads (backbone frozen)
    first, later = (s["train"]["trainable_params"]["main"] for s in res["stages"][:2])
    assert "backbone" in first and "backbone" not in later and first["total"] > later["total"] > 0
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["sr_matrix"] == res["sr_matrix"]
    assert (out / "eval" / "stage_4.json").exists() and (out / "logs").is_dir()
    # the run's own report: tables, SR heatmap and per-stage curves (no knowledge spaces)
    report = (out / "report.md").read_text()
    assert report.startswith("# dell-rl lifelong run: finetune, seed 0 (tiny config)")
    assert {p.name for p in (out / "plots").iterdir()} == {"sr_matrix_finetune.png", "per_stage.png"}
    assert "Behind each number: each SR is over 1 evaluation route(s) per ability" in " ".join(report.split())
    probes = report[report.index("Forgetting probes"):]
    assert " m/s, " in probes.split("\n\n")[1] and "Trainable params" in probes


@pytest.fixture(scope="module")
def dell_run(tiny_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "dell"
    return out, run_lifelong(tiny_config, "dell", 0, out, progress=False)


def test_dell_grows_knowledge_spaces(dell_run):
    out, res = dell_run
    sizes = [s["knowledge_spaces"] for s in res["stages"]]
    assert all(s["K_t"] >= 1 and s["K_f"] >= 1 for s in sizes)
    assert sizes[-1]["K_t"] >= sizes[0]["K_t"]  # old clusters persist as tasks arrive
    assert res["artifacts"]["fks_samples"] == "fks_samples.npz"
    fks = np.load(out / "fks_samples.npz")
    assert fks["features"].shape[0] == fks["ability"].shape[0] > 0
    assert set(fks["ability"].tolist()) == set(range(5))
    anchors = np.load(out / "trajectory_anchors.npz")
    assert anchors["stage_4"].shape[1:] == (10, 2)
    assert res["cost"]["extra_memory_bytes"] > 0
    drift = [s["probes"]["trajectory_anchors"] for s in res["stages"]]
    assert drift[0]["mean_drift_m"] == 0.0 and all(d["alive"] == k["K_t"] for d, k in zip(drift, sizes, strict=True))
    assert all(d["born"] >= d["alive"] for d in drift)
    # per space, the shares of every ability seen so far; at its own task's end an ability's
    # frames are all on the components they were assigned then
    abilities = res["abilities"]
    for i, stage in enumerate(res["stages"]):
        shares = stage["probes"]["knowledge_spaces"]
        assert set(shares) == {"trajectory", "feature"}
        for space in shares.values():
            assert list(space) == abilities[:i + 1]
            assert space[abilities[i]]["same_component"] == 1.0
            assert all(0.0 <= v <= 1.0 for got in space.values() for v in got.values())
    # the run's report shows them: after task 1 its frames are all on components born in it
    report = (out / "report.md").read_text()
    components = report[report.index("Knowledge-space components (TKS · FKS;"):].split("\n\n")[1]
    first_row = next(line for line in components.splitlines() if line.startswith("| After task 1"))
    assert "| 100 / 100 % · 100 / 100 % |" in first_row
    assert {"ffem", "tfem"} <= set(res["stages"][1]["train"]["trainable_params"]["main"])
    assert {p.name for p in (out / "plots").iterdir()} == {
        "sr_matrix_dell.png", "per_stage.png", "knowledge_spaces.png", "fks_tsne_dell.png", "anchors_dell.png"}
    # the run's checkpoint rebuilds its DeLL model, anchor tables included (dell eval --run)
    from dell_rl.study.run_policy import load_run

    run = load_run(out)
    assert run["strategy"] == "dell" and run["progress"]["task"] == 5
    assert run["model"].trajectory_space.anchors()["means"].shape[0] == sizes[-1]["K_t"]


def test_sigkill_during_task_2_then_resume_gives_the_same_results(tiny_config, finetune_run, tmp_path):
    _, reference = finetune_run
    out = tmp_path / "killed"
    # on entering task 2's second epoch, its first epoch's checkpoint written (a self-kill: a
    # frozen-backbone epoch of the tiny config is over before a poll from outside would see it)
    dell_killed(("dell_rl.trainers.trainer:LifelongTrainer._epoch", 2), *_lifelong_args(tiny_config, "finetune", out),
                after=("dell_rl.trainers.trainer:LifelongTrainer.train_task", 2))
    assert load_tensors(out / "checkpoint.pt")["task_progress"]["index"] == 1
    assert not (out / "results.json").exists()
    with pytest.raises(CheckpointError, match="resume"):
        run_lifelong(tiny_config, "finetune", 0, out, progress=False)
    resumed = run_lifelong(tiny_config, "finetune", 0, out, resume=True, progress=False)
    assert strip_timings(resumed) == strip_timings(reference)


def test_sigkill_during_the_evaluation_after_task_2_then_resume(tiny_config, finetune_run, tmp_path):
    """Killed inside the closed-loop evaluation after task 2: the checkpoint says 'evaluate task
    2 next', the resumed run evaluates it again and ends with the uninterrupted results."""
    _, reference = finetune_run
    out = tmp_path / "killed"
    # the 3rd lockstep step of the 2nd evaluation: a tiny policy's routes may all end within
    # 20 steps, and a later count then lands in the evaluation after task 3
    dell_killed(("dell_rl.evaluation.rollout:LockstepRoutes._act", 3),
                *_lifelong_args(tiny_config, "finetune", out),
                after=("dell_rl.study.protocol:evaluate", 2))
    study = load_checkpoint(out / "checkpoint.pt")["study"]
    assert (study["task"], study["phase"], len(study["stages"])) == (1, "eval", 1)
    assert (out / "eval" / "stage_0.json").exists() and not (out / "eval" / "stage_1.json").exists()
    resumed = run_lifelong(tiny_config, "finetune", 0, out, resume=True, progress=False)
    assert strip_timings(resumed) == strip_timings(reference)
    assert strip_timings(json.loads((out / "eval" / "stage_1.json").read_text())) == strip_timings(
        json.loads((finetune_run[0] / "eval" / "stage_1.json").read_text()))


def test_sigkill_during_a_dpmm_refit_then_resume(tiny_config, dell_run, tmp_path):
    """Killed inside the feature-space refit after task 1's last epoch (at its second memoVB lap):
    the run resumes from the epoch before, DPMM states from the checkpoint, and ends with the
    uninterrupted results, anchors included."""
    ref_dir, reference = dell_run
    out = tmp_path / "killed"
    dell_killed(("dell_rl.dpmm.mixture:DPMM._pass", 1), *_lifelong_args(tiny_config, "dell", out),
                after=("dell_rl.trainers.refit:KnowledgeSpaceRefit.refit_features", 3))
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["task_progress"]["index"] == 0 and ckpt["study"]["phase"] == "train"
    resumed = run_lifelong(tiny_config, "dell", 0, out, resume=True, progress=False)
    assert strip_timings(resumed) == strip_timings(reference)
    for name in ("fks_samples.npz", "trajectory_anchors.npz"):
        with np.load(out / name) as got, np.load(ref_dir / name) as want:
            assert got.files == want.files and all(np.array_equal(got[k], want[k]) for k in want.files), name


def test_bad_input_is_named(tiny_config, tmp_path):
    with pytest.raises(ValueError, match="unknown strategy 'sgd'; choose one of finetune"):
        run_lifelong(tiny_config, "sgd", 0, tmp_path / "a", progress=False)
    cfg = load_config(tiny_config)
    empty = cfg.replace(data={"dir": str(tmp_path / "nothing")})
    with pytest.raises(StorageError, match="dell collect --config"):
        run_lifelong(empty, "finetune", 0, tmp_path / "b", progress=False)
    with pytest.raises(ValueError, match="unknown key.*epoch.*valid keys"):
        cfg.replace(train={"epoch": 3})
    with pytest.raises(ValueError, match="unknown section"):
        load_config({"trian": {}})


def test_checkpoint_of_another_config_is_refused(tiny_config, finetune_run, tmp_path):
    out, _ = finetune_run
    other = load_config(tiny_config).replace(train={"lr": 1e-4})
    with pytest.raises(CheckpointError, match="another config"):
        run_lifelong(other, "finetune", 0, out, resume=True, progress=False)
