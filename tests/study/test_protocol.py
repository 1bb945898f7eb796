"""The whole lifelong protocol on the tiny config: two strategies, resume after SIGKILL, bad input."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from dell_rl.data.storage import StorageError
from dell_rl.study.config import load_config
from dell_rl.study.protocol import run_lifelong
from dell_rl.trainers.checkpoint import CheckpointError

_TIMING = ("wall_time", "started", "versions", "eval_wall_time_s")


def _strip(obj):
    """Results without what may differ between two runs of the same seed (timings, versions)."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not any(t in k for t in _TIMING)}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def finetune_run(tiny_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "finetune"
    return out, run_lifelong(tiny_config, "finetune", 0, out, progress=False)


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
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["sr_matrix"] == res["sr_matrix"]
    assert (out / "eval" / "stage_4.json").exists() and (out / "logs").is_dir()


def test_dell_grows_knowledge_spaces(tiny_config, tmp_path):
    res = run_lifelong(tiny_config, "dell", 0, tmp_path / "dell", progress=False)
    sizes = [s["knowledge_spaces"] for s in res["stages"]]
    assert all(s["K_t"] >= 1 and s["K_f"] >= 1 for s in sizes)
    assert sizes[-1]["K_t"] >= sizes[0]["K_t"]  # old clusters persist as tasks arrive
    assert res["artifacts"]["fks_samples"] == "fks_samples.npz"
    import numpy as np

    fks = np.load(tmp_path / "dell" / "fks_samples.npz")
    assert fks["features"].shape[0] == fks["ability"].shape[0] > 0
    assert set(fks["ability"].tolist()) == set(range(5))
    anchors = np.load(tmp_path / "dell" / "trajectory_anchors.npz")
    assert anchors["stage_4"].shape[1:] == (10, 2)
    assert res["cost"]["extra_memory_bytes"] > 0
    # the run's checkpoint rebuilds its DeLL model, anchor tables included (dell eval --run)
    from dell_rl.study.run_policy import load_run

    run = load_run(tmp_path / "dell")
    assert run["strategy"] == "dell" and run["progress"]["task"] == 5
    assert run["model"].trajectory_space.anchors()["means"].shape[0] == sizes[-1]["K_t"]


def test_sigkill_during_task_2_then_resume_gives_the_same_results(tiny_config, finetune_run, tmp_path):
    _, reference = finetune_run
    out = tmp_path / "killed"
    code = ("import sys; from dell_rl.cli import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "lifelong", "--config", str(tiny_config), "--strategy",
         "finetune", "--seed", "0", "--out", str(out), "--no-progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = out / "checkpoint.pt"
    deadline = time.time() + 240
    killed_at = None
    try:
        while time.time() < deadline and proc.poll() is None:
            if ckpt.exists():
                try:
                    state = torch.load(ckpt, map_location="cpu", weights_only=True)
                except Exception:  # being replaced this instant
                    state = None
                tp = state and state.get("task_progress")
                if tp and tp["index"] == 1:  # mid task 2: an epoch done, more to come
                    os.kill(proc.pid, signal.SIGKILL)
                    killed_at = tp
                    break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert killed_at is not None, f"the run never reached task 2: {proc.stderr.read().decode()[-2000:]}"
    assert not (out / "results.json").exists()
    with pytest.raises(CheckpointError, match="resume"):
        run_lifelong(tiny_config, "finetune", 0, out, progress=False)
    resumed = run_lifelong(tiny_config, "finetune", 0, out, resume=True, progress=False)
    assert _strip(resumed) == _strip(reference)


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
