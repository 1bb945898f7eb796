"""``dell lifelong`` under torchrun: 2 gloo ranks on the tiny protocol (its first two abilities,
DeLL). The run completes, both ranks hold the same weights and anchor tables after every task,
a run whose rank 0 is SIGKILLed mid-epoch (torchrun then stops rank 1) resumes under torchrun to
the uninterrupted run's results, and a batch the ranks cannot share is refused before anything
is written."""

import json

import numpy as np
import pytest
import yaml
from kill_helpers import strip_timings
from torchrun_helpers import assert_same, gloo_available, rank_dumps, torchrun_dell

from dell_rl.cli import main
from dell_rl.data.storage import TaskStorage
from dell_rl.study.config import load_config
from dell_rl.trainers.checkpoint import load_checkpoint

pytestmark = pytest.mark.skipif(not gloo_available(), reason="torch.distributed with gloo is not available")

ABILITIES = ["EmgBrake", "TSign"]


def _args(config, out):
    return ["lifelong", "--config", str(config), "--strategy", "dell", "--seed", "0", "--out", str(out),
            "--no-progress"]


@pytest.fixture(scope="module")
def two_tasks(tiny_config, tmp_path_factory):
    """The tiny config (its storages) with the first two abilities only, and no FKS samples (their
    t-SNE is most of a tiny run's report)."""
    values = yaml.safe_load(tiny_config.read_text())
    values["abilities"] = ABILITIES
    values["train"]["fks_samples_per_task"] = 0
    path = tmp_path_factory.mktemp("torchrun") / "two_tasks.yaml"
    path.write_text(yaml.safe_dump(values))
    return path


@pytest.fixture(scope="module")
def ddp_run(two_tasks, tmp_path_factory):
    """``(run_dir, results, dumps)`` of an uninterrupted 2-rank run; ``dumps``: task → each
    rank's model and strategy state after it."""
    root = tmp_path_factory.mktemp("ddp")
    out, dump = root / "run", root / "dump"
    dump.mkdir()
    proc = torchrun_dell(root, *_args(two_tasks, out), dump=dump)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out, json.loads((out / "results.json").read_text()), rank_dumps(dump)


def _epoch_frames(n: int, batch: int = 16, ranks: int = 2) -> int:
    full, rest = divmod(n, batch)
    return full * batch + (rest // ranks * ranks if rest >= 2 * ranks else 0)


def test_two_ranks_run_the_protocol_with_the_same_models_after_every_task(ddp_run, two_tasks):
    out, res, dumps = ddp_run
    cfg = load_config(two_tasks)
    assert [s["after_task"] for s in res["stages"]] == ABILITIES and len(res["sr_matrix"]) == 2
    assert sorted(dumps) == [0, 1]
    for task, (rank0, rank1) in dumps.items():
        assert_same(rank0, rank1, f"after task {task}")  # weights, BN statistics, anchors, DPMM state
        for space in ("trajectory_space", "feature_space"):
            assert int(rank0["model"][f"{space}.active"].sum()) >= 1
    # every rank's frames counted: a task's batches of 16 (8 a rank), then what is left shared out evenly
    epochs = [cfg.train.epochs_aux + cfg.train.epochs, cfg.train.epochs]
    seen = sum(e * _epoch_frames(len(TaskStorage.open(cfg.data_dir / a))) for e, a in zip(epochs, ABILITIES, strict=True))
    assert res["cost"]["frames_seen"] == seen
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["trainer"]["world_size"] == 2 and len(ckpt["trainer"]["torch_rng_ranks"]) == 2
    assert (out / "report.md").exists() and (out / "eval" / "stage_1.json").exists()


def test_sigkill_of_rank_0_mid_epoch_then_resume_under_torchrun(ddp_run, two_tasks, tmp_path):
    """Rank 0 dies at the 2nd step of task 2's 2nd epoch; torchrun stops rank 1. Resumed with
    torchrun from the epoch checkpoint before, the run ends with the uninterrupted results."""
    ref_dir, reference, _ = ddp_run
    out = tmp_path / "run"
    killed = torchrun_dell(tmp_path, *_args(two_tasks, out), kill=("dell_rl.trainers.trainer:LossStep.forward", 2),
                           after=("dell_rl.trainers.trainer:LifelongTrainer._epoch", 5))
    assert killed.returncode != 0 and "SIGKILL" in killed.stderr, killed.stderr[-4000:]
    progress = load_checkpoint(out / "checkpoint.pt")["task_progress"]
    assert (progress["index"], progress["epoch"]) == (1, 1) and not (out / "results.json").exists()
    resumed = torchrun_dell(tmp_path, "lifelong", "--resume", str(out), "--no-progress")
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    assert strip_timings(json.loads((out / "results.json").read_text())) == strip_timings(reference)
    with np.load(out / "trajectory_anchors.npz") as got, np.load(ref_dir / "trajectory_anchors.npz") as want:
        assert got.files == want.files and all(np.array_equal(got[k], want[k]) for k in want.files)


def test_a_batch_the_ranks_cannot_share_is_refused_before_anything_is_written(tiny_config, tmp_path,
                                                                               monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "3")  # as torchrun --nproc_per_node 3 sets it (tiny: batch 16)
    monkeypatch.setenv("RANK", "0")
    out = tmp_path / "run"
    assert main(_args(tiny_config, out)) == 2
    err = capsys.readouterr().err
    assert "train.batch_size=16 does not divide among 3 ranks" in err and "--set train.batch_size=15" in err
    assert not any(tmp_path.iterdir())


def test_commands_that_do_not_train_refuse_torchrun(monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["eval", "--policy", "expert", "--routes-per-ability", "1"]) == 2
    assert "dell eval does not run under torchrun (WORLD_SIZE=2)" in capsys.readouterr().err
