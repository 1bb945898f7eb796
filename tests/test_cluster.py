"""The Ray backend of collection and evaluation writes what the local backend writes.

A real Ray cluster (``ray start --head`` with 2 CPUs, in a subprocess) serves every test here;
the local path runs the same jobs in spawn processes, and storages and records are compared
frame for frame and field for field (``wall_time`` aside).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from dell_rl.cli import main
from dell_rl.cluster import check_backend, import_ray, ray_session
from dell_rl.collectors.collect import collect_task
from dell_rl.collectors.dagger import collect_dagger
from dell_rl.data.keys import ObservationSpec
from dell_rl.evaluation import evaluate
from dell_rl.modules import DrivingPolicy, ModelConfig, make_model

SMALL = {"observation": {"semantic_stride": 4}}


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend must be one of local, ray"):
        check_backend("slurm")
    with pytest.raises(ValueError, match="backend must be one of local, ray"):
        evaluate("expert", ["Merge"], 1, backend="mpi", progress=False)


def test_without_ray_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'dell-rl\[ray\]'"):
        import_ray()


def test_an_unreachable_cluster_is_a_clear_error_and_writes_nothing(tmp_path, capsys):
    pytest.importorskip("ray")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "eval.json"
    code = main(["eval", "--policy", "expert", "--abilities", "Merge", "--routes-per-ability", "1",
                 "--backend", "ray", "--ray-address", f"127.0.0.1:{port}", "--out", str(out),
                 "--no-progress"])
    assert code != 0 and not out.exists()
    assert "no Ray cluster answers" in capsys.readouterr().err
    code = main(["eval", "--policy", "expert", "--abilities", "Merge", "--routes-per-ability", "1",
                 "--ray-address", f"127.0.0.1:{port}", "--no-progress"])
    assert code != 0 and "--ray-address needs --backend ray" in capsys.readouterr().err


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A 2-CPU Ray head node of its own (``ray start --head``); yields its address."""
    pytest.importorskip("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray_bin = Path(sys.executable).with_name("ray")
    # Ray >= 2.59 refuses `ray start` without an auth token unless told the cluster has none
    # (this one lives for the module, on this machine)
    env = {**os.environ, "RAY_worker_niceness": "0", "RAY_AUTH_MODE": "disabled"}
    started = subprocess.run([str(ray_bin), "start", "--head", "--num-cpus", "2", "--port", str(port),
                              "--include-dashboard", "false", "--disable-usage-stats"],
                             env=env, capture_output=True, text=True, timeout=180)
    assert started.returncode == 0, started.stdout[-2000:] + started.stderr[-2000:]
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], env=env, capture_output=True, timeout=120)


def test_collection_on_ray_writes_the_local_storage(cluster, tmp_path):
    local = collect_task("TSign", 400, tmp_path / "local", workers=2, envs_per_worker=2,
                         progress=False, env_config=SMALL, steps_per_batch=40)
    with ray_session(cluster):
        remote = collect_task("TSign", 400, tmp_path / "ray", workers=2, envs_per_worker=2,
                              progress=False, env_config=SMALL, steps_per_batch=40, backend="ray")
    assert remote.meta["rounds"][0]["backend"] == "ray"
    assert remote.meta["episode_ids"] == local.meta["episode_ids"] == list(range(remote.meta["episodes"]))
    assert (remote[:] == local[:]).all()


def test_evaluation_on_ray_gives_the_local_records(cluster, tmp_path, monkeypatch):
    jobs = dict(abilities=["Merge", "TSign"], routes_per_ability=2, seed=3, workers=2, progress=False)
    local = evaluate("expert_plan", **jobs)
    monkeypatch.setenv("RAY_ADDRESS", cluster)
    out = tmp_path / "eval.json"
    assert main(["eval", "--policy", "expert_plan", "--abilities", "Merge,TSign",
                 "--routes-per-ability", "2", "--seed", "3", "--workers", "2", "--backend", "ray",
                 "--out", str(out), "--no-progress"]) == 0
    remote = json.loads(out.read_text())
    assert remote["config"]["backend"] == "ray"
    strip = [{**r.to_dict(), "wall_time": 0.0} for r in local.records]
    assert [{**r, "wall_time": 0.0} for r in remote["routes"]] == strip


def test_a_dagger_round_on_ray_writes_the_local_round(cluster, tmp_path, monkeypatch):
    """A learner model drives the round on a Ray actor (its weights travel with the collector)
    and the expert labels the states: the same frames as the same round in a local process."""
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    model = make_model(ModelConfig.from_size("tiny", architecture="baseline"), ObservationSpec(**SMALL["observation"]))
    learner = DrivingPolicy(model.driving_copy())
    stores = {}
    for backend in ("local", "ray"):
        root = tmp_path / backend
        collect_task("Merge", 60, root, progress=False, env_config=SMALL, headroom=400)
        if backend == "ray":
            monkeypatch.setenv("RAY_ADDRESS", cluster)
        stores[backend] = collect_dagger(learner, "Merge", 120, root, beta=0.0, env_config=SMALL,
                                         workers=1, envs_per_worker=2, progress=False,
                                         steps_per_batch=40, backend=backend)
    local, remote = stores["local"], stores["ray"]
    assert remote.meta["rounds"][-1]["backend"] == "ray"
    assert remote.meta["rounds"][-1]["learner_frames"] == local.meta["rounds"][-1]["learner_frames"] > 0
    assert len(remote) == len(local)
    assert (remote[:] == local[:]).all()
