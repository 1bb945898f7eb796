"""Checkpoints: read without running code, older ones refused with the way on, a full disk keeps
the previous one."""

import pickle
import random
import subprocess
import sys

import numpy as np
import pytest
import torch
from crafted_files import WritesAFile

from dell_rl.cli import main
from dell_rl.study.run_policy import load_run
from dell_rl.trainers.checkpoint import (
    CHECKPOINT_FILE,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)


def _crafted(kind: str, path, marker):
    """A checkpoint file whose pickle would run ``touch marker``: written by ``torch.save``, or a
    bare pickle of the given protocol."""
    payload = {"format": "dell-rl lifelong checkpoint", "version": 2, "trainer": WritesAFile(marker)}
    if kind == "torch.save":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload, protocol=int(kind.removeprefix("pickle-"))))


@pytest.mark.parametrize("kind", ["torch.save", "pickle-2", "pickle-5"])
def test_a_crafted_checkpoint_is_refused_and_runs_nothing(kind, tmp_path, capsys):
    run_dir, marker = tmp_path / "run", tmp_path / "pwned"
    run_dir.mkdir()
    _crafted(kind, run_dir / CHECKPOINT_FILE, marker)
    assert pickle.loads(pickle.dumps(WritesAFile(tmp_path / "proof"))) == 0 and (tmp_path / "proof").exists()
    (tmp_path / "proof").unlink()  # the payload does run when unpickled the unsafe way
    with pytest.raises(CheckpointError, match="dell-rl does not read it" if kind != "pickle-5" else "not a readable"):
        load_checkpoint(run_dir / CHECKPOINT_FILE)
    with pytest.raises(CheckpointError):
        load_run(run_dir)  # dell eval --run, collectors/dagger.py run=
    assert main(["eval", "--run", str(run_dir), "--routes-per-ability", "1"]) == 2
    assert "checkpoint" in capsys.readouterr().err
    assert not marker.exists()


def test_the_message_names_the_globals_and_the_way_on(tmp_path):
    _crafted("torch.save", tmp_path / CHECKPOINT_FILE, tmp_path / "pwned")
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path / CHECKPOINT_FILE)
    text = str(err.value)
    assert "posix.system" in text and "start the run again in a new run directory" in text
    assert "do not open it with torch.load(weights_only=False)" in text


def test_checkpoints_of_version_1_are_refused_with_the_way_on(tmp_path):
    path = tmp_path / CHECKPOINT_FILE
    v1 = {"format": "dell-rl lifelong checkpoint", "version": 1, "config_hash": "h"}
    torch.save({**v1, "study": {"anchors": [np.zeros((2, 10, 2), np.float32)]}}, path)  # as DeLL wrote it
    with pytest.raises(CheckpointError, match=r"numpy\.ndarray.*before checkpoint version 2.*start the run again"):
        load_checkpoint(path)
    torch.save({**v1, "study": {"anchors": []}}, path)  # a run without numpy arrays in it
    with pytest.raises(CheckpointError, match="checkpoint version 1, this dell-rl reads version 2.*start the run again"):
        load_checkpoint(path)


@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_a_damaged_checkpoint_is_named(damage, tmp_path):
    path = tmp_path / CHECKPOINT_FILE
    save_checkpoint(path, {"w": torch.ones(100)}, config_hash="h")
    raw = path.read_bytes()
    path.write_bytes(b"" if damage == "empty" else raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match=f"{path} is {damage}.*start the run again"):
        load_checkpoint(path)


def test_save_refuses_what_a_safe_load_could_not_read(tmp_path):
    path = tmp_path / CHECKPOINT_FILE
    save_checkpoint(path, {"study": {"sr": [np.float64(50.0)]}}, config_hash="h")  # numpy scalars: converted
    assert load_checkpoint(path)["study"]["sr"] == [50.0]
    with pytest.raises(TypeError, match="study/fks/0/features is a numpy.ndarray; store a torch.Tensor"):
        save_checkpoint(path, {"study": {"fks": [{"features": np.zeros(3)}]}}, config_hash="h")
    with pytest.raises(TypeError, match="trainer/rng is a random.Random"):
        save_checkpoint(path, {"trainer": {"rng": random.Random(0)}}, config_hash="h")
    assert load_checkpoint(path)["study"]["sr"] == [50.0]  # the previous one is untouched


_FULL_DISK = r"""
import resource, signal, sys, torch
from dell_rl.trainers.checkpoint import load_checkpoint, save_checkpoint
path = sys.argv[1]
save_checkpoint(path, {"step": 1, "w": torch.zeros(10)}, config_hash="h")
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
try:
    save_checkpoint(path, {"step": 2, "w": torch.zeros(1_000_000)}, config_hash="h")
except OSError as err:
    print(type(err).__name__, err)
print("step", load_checkpoint(path)["step"])
"""


def test_a_full_disk_while_saving_keeps_the_previous_checkpoint(tmp_path):
    """A real size limit (RLIMIT_FSIZE, as a full disk): the 4 MB checkpoint does not fit."""
    path = tmp_path / CHECKPOINT_FILE
    out = subprocess.run([sys.executable, "-c", _FULL_DISK, str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"DiskFullError [Errno 27] no room to write {path} (File too large); its previous version is " \
           "unchanged: free disk space" in out.stdout
    assert "step 1" in out.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_FILE]  # no temporary file left
