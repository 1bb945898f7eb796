"""Imports killed or out of disk: the storage is complete or absent, never half; a commit that
finds the disk full keeps the previous commit readable."""

import errno

import pytest
from kill_helpers import dell_killed
from storage_frames import contract_episode, contract_storage

from dell_rl.cli import main
from dell_rl.data import atomic
from dell_rl.data.atomic import DiskFullError
from dell_rl.data.mcap_io import export_mcap
from dell_rl.data.minari_io import export_minari
from dell_rl.data.npz_io import export_npz
from dell_rl.data.storage import META_FILE, StorageError, TaskStorage

#: import command → (how to write its input from a storage, the call that SIGKILLs it halfway)
IMPORTS = {
    "import-npz": (lambda st, d: export_npz(st.root, d), ("TaskStorage.update_meta", 1)),
    "import-mcap": (lambda st, d: export_mcap(st.root, d), ("TaskStorage.update_meta", 1)),
    "import-minari": (lambda st, d: export_minari(st, d, dataset_id="drill-v0"), ("TaskStorage.append", 2)),
}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return contract_storage(tmp_path_factory.mktemp("src") / "Merge")


@pytest.mark.parametrize("command", list(IMPORTS))
def test_sigkill_during_an_import_leaves_no_storage_then_the_rerun_completes(command, source, tmp_path, capsys):
    write, (target, call) = IMPORTS[command]
    write(source, tmp_path / "in")
    src = tmp_path / "in" / "drill-v0" if command == "import-minari" else tmp_path / "in"
    dest = tmp_path / "data" / "Merge"
    args = ["data", command, str(src), str(dest)] + ([] if command == "import-mcap" else ["--ability", "Merge"])
    dell_killed((f"dell_rl.data.storage:{target}", call), *args)
    assert not dest.exists()  # frames were written, but only into the hidden build directory
    (build,) = (tmp_path / "data").iterdir()
    assert build.name.startswith(".Merge.") and (build / META_FILE).exists()
    with pytest.raises(StorageError, match="unfinished build.*delete it and run the import again"):
        TaskStorage.open(build)
    assert main(["data", "info", str(tmp_path / "data")]) == 2  # the half build is not listed
    assert "no task storage" in capsys.readouterr().err
    assert main(args) == 0
    st = TaskStorage.open(dest)
    assert st.meta["complete"] and st.episode_ids == source.episode_ids and len(st) == len(source)
    assert [p.name for p in (tmp_path / "data").iterdir()] == ["Merge"]  # the leftover is gone


def _fail_writes_after(monkeypatch, n_bytes: int, err: int = errno.ENOSPC):
    """Every atomic write from now on fails with ``err`` once it has written ``n_bytes``."""
    real = atomic.os.fdopen

    class Full:
        def __init__(self, f):
            self.f, self.left = f, n_bytes

        def write(self, data):
            if len(data) > self.left:
                self.f.write(bytes(memoryview(data)[: self.left]))
                raise OSError(err, "No space left on device")
            self.left -= len(data)
            return self.f.write(data)

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.f.__exit__(*exc)

    monkeypatch.setattr(atomic.os, "fdopen", lambda fd, mode: Full(real(fd, mode)))


def test_a_full_disk_during_a_commit_keeps_the_previous_commit(tmp_path, monkeypatch):
    st = contract_storage(tmp_path / "Merge", ids_lengths=((0, 5),), capacity=20)
    st = TaskStorage.open(tmp_path / "Merge")
    before = st[:].clone()
    _fail_writes_after(monkeypatch, 64)
    with pytest.raises(DiskFullError, match=r"no room to write .*Merge/(storage/storage_metadata|meta)\.json "
                                            r"\(No space left on device\); its previous version is unchanged"):
        st.append(contract_episode(1, 4), [(1, 1001, 4)])
    monkeypatch.undo()
    again = TaskStorage.open(tmp_path / "Merge")
    assert again.episode_ids == [0] and (again[:] == before).all()
    assert sorted(p.name for p in (tmp_path / "Merge").iterdir()) == ["meta.json", "storage"]  # no temp file
    again.append(contract_episode(1, 4), [(1, 1001, 4)])  # room again: the commit goes through
    assert TaskStorage.open(tmp_path / "Merge").episode_ids == [0, 1]
