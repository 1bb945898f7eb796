"""Task storage ⇄ Minari layout: exact round trip, hand-written Minari files, key_map, errors, CLI."""

import json
import sys
import warnings

import h5py
import numpy as np
import pytest
import torch
from gymnasium import spaces
from storage_frames import ROUND_TRIP_FIELDS
from storage_frames import assert_identical as assert_storages_identical

from dell_rl.cli import main
from dell_rl.collectors import collect_task
from dell_rl.data import keys, minari_io
from dell_rl.data.minari_io import MAIN_FILE, METADATA_FILE, export_minari, import_minari
from dell_rl.data.npz_io import import_npz
from dell_rl.data.storage import StorageError, TaskStorage

E = len(keys.EGO_FEATURES)
SMALL = {"observation": {"bev_size": 16, "max_objects": 4}}


@pytest.fixture(scope="module")
def storage(tmp_path_factory):
    # two expert episodes (Merge routes 0 and 1) on a small observation
    return collect_task("Merge", 250, tmp_path_factory.mktemp("collected"), workers=1, progress=False,
                        env_config=SMALL)


def assert_identical(a: TaskStorage, b: TaskStorage) -> None:
    assert_storages_identical(a, b, ROUND_TRIP_FIELDS + ("env_config", "rounds", "next_route", "complete"))


def leftovers(parent):
    """Anything an import or export left in ``parent`` (temporary directories included)."""
    return sorted(p.name for p in parent.iterdir()) if parent.exists() else []


# --- a hand-written Minari dataset ------------------------------------------------------------
def write_episode(f, i, t=4, seed=None, names=None, infos_len=None, skip=(), **override):
    """One episode group as Minari writes it: Dict observations and infos with T+1 entries."""
    names = names or {}
    n_info = t + 1 if infos_len is None else infos_len
    g = f.create_group(f"episode_{i}")
    g.attrs["id"] = i
    g.attrs["total_steps"] = t
    if seed is not None:
        g.attrs["seed"] = seed
    base = 100 * i
    arrays = {
        "observations/bev": (np.arange(t + 1)[:, None, None, None] / 10 + np.zeros((7, 8, 8))).astype(np.float32),
        "observations/objects": np.arange((t + 1) * 4 * 10, dtype=np.float64).reshape(t + 1, 4, 10) + base,
        "observations/ego": np.arange((t + 1) * E, dtype=np.float32).reshape(t + 1, E) + base,
        "actions": np.arange(t * 2, dtype=np.float32).reshape(t, 2),
        "rewards": np.linspace(0, 1, t),
        "terminations": np.arange(t) == t - 1,
        "truncations": np.zeros(t, bool),
        "infos/expert/waypoints": np.arange(n_info * 20, dtype=np.float32).reshape(n_info, 10, 2) + base,
        "infos/expert/target_speed": (np.arange(n_info) % 10 * 1.5).astype(np.float32),
        "infos/expert/action": np.ones((n_info, 2), np.float32),
        "infos/speed": np.arange(n_info, dtype=np.float64),  # a highway-env info the converter ignores
        "infos/crashed": np.zeros(n_info, bool),
    }
    arrays.update(override)
    for path, a in arrays.items():
        if path not in skip:
            g.create_dataset(names.get(path, path), data=a)
    return g


def minari_dataset(root, episodes=((0, 4, 7), (1, 3, None)), dataset_id="test-drive-v0", **kw):
    """``root/<dataset_id>/data/main_data.hdf5`` (+ metadata.json) with ``(id, T, seed)`` episodes."""
    data = root / dataset_id / "data"
    data.mkdir(parents=True)
    with h5py.File(data / MAIN_FILE, "w", track_order=True) as f:
        for i, t, seed in episodes:
            write_episode(f, i, t, seed, **kw)
        f.attrs["total_episodes"] = len(episodes)
    (data / METADATA_FILE).write_text(json.dumps({"dataset_id": dataset_id, "data_format": "hdf5",
                                                  "total_episodes": len(episodes)}))
    return root / dataset_id


class TestRoundTrip:
    def test_storage_minari_storage_is_identical(self, storage, tmp_path):
        path = export_minari(storage.root, tmp_path / "minari")
        assert path == tmp_path / "minari" / "dell-merge-v0"
        back = import_minari(path, tmp_path / "back" / "Merge", "Merge")
        assert_identical(storage, back)
        assert_identical(storage, TaskStorage.open(tmp_path / "back" / "Merge"))
        assert back.meta["minari_dataset_id"] == "dell-merge-v0"
        assert leftovers(tmp_path / "back") == ["Merge"] and leftovers(tmp_path / "minari") == ["dell-merge-v0"]

    def test_export_takes_a_storage_object_and_an_id(self, storage, tmp_path):
        path = export_minari(storage, tmp_path, dataset_id="dell/merge-expert-v3")
        assert path == tmp_path / "dell" / "merge-expert-v3"
        assert_identical(storage, import_minari(path / "data" / MAIN_FILE, tmp_path / "st" / "Merge", "Merge"))

    def test_written_layout_is_minari(self, storage, tmp_path):
        path = export_minari(storage, tmp_path)
        meta = json.loads((path / "data" / METADATA_FILE).read_text())
        assert {k: meta[k] for k in ("dataset_id", "total_episodes", "total_steps", "data_format")} == {
            "dataset_id": "dell-merge-v0", "total_episodes": 2, "total_steps": len(storage), "data_format": "hdf5"}
        assert meta["minari_version"] == minari_io.MINARI_VERSION and meta["jpeg_encoding"] is False
        assert meta["dell_rl"]["key_map"]["episode"] == "infos/episode"
        frames = storage[:]
        with h5py.File(path / "data" / MAIN_FILE, "r") as f:
            assert sorted(f) == ["episode_0", "episode_1"]
            for i, (episode, start, end) in enumerate(storage.episode_spans()):
                g, t = f[f"episode_{i}"], end - start
                assert (g.attrs["id"], g.attrs["total_steps"], g.attrs["seed"]) == (i, t, storage.meta["seeds"][i])
                assert (g["infos/episode"][:] == episode).all() and g["infos/episode"].shape == (t + 1,)
                assert g["observations/bev"].shape == (t + 1, 7, 16, 16)
                assert g["observations/ego"].shape == (t + 1, E)
                np.testing.assert_array_equal(g["observations/ego"][:t], frames["obs", "ego"][start:end].numpy())
                assert g["actions"].shape == (t, 2) and g["rewards"].shape == (t,)
                assert g["terminations"].dtype == bool and g["truncations"].shape == (t,)
                assert g["infos/expert/waypoints"].shape == (t + 1, 10, 2)
                assert g["infos/expert/target_speed"].dtype == np.float32
                assert bool(g["terminations"][-1] or g["truncations"][-1])
            # the spaces deserialise as Minari does it, and hold the data
            obs_space = json.loads(meta["observation_space"])
            assert obs_space["type"] == "Dict" and set(obs_space["subspaces"]) == {"bev", "objects", "ego"}
            for name, sub in obs_space["subspaces"].items():
                box = spaces.Box(low=np.array(sub["low"], sub["dtype"]), high=np.array(sub["high"], sub["dtype"]),
                                 shape=tuple(sub["shape"]), dtype=np.dtype(sub["dtype"]))
                assert box.contains(f[f"episode_0/observations/{name}"][0]), name
            act = json.loads(meta["action_space"])
            box = spaces.Box(low=np.array(act["low"], act["dtype"]), high=np.array(act["high"], act["dtype"]),
                             dtype=np.dtype(act["dtype"]))
            assert box.shape == (2,) and box.contains(f["episode_0/actions"][0])

    def test_storage_without_actions_round_trips(self, tmp_path):
        """An NPZ-imported storage (no action, no next/*) gets Minari's members but reads back as it was."""
        t = 5
        np.savez(tmp_path / "ep.npz", **{"obs/bev": np.random.rand(t, 7, 8, 8).astype(np.float32),
                                          "obs/objects": np.zeros((t, 4, 10), np.float32),
                                          "obs/ego": np.zeros((t, E), np.float32),
                                          "expert/waypoints": np.zeros((t, 10, 2), np.float32),
                                          "expert/target_speed": np.arange(t, dtype=np.float32)})
        st = import_npz(tmp_path, tmp_path / "npz" / "GiveWay", "GiveWay")
        path = export_minari(st, tmp_path / "minari")
        with h5py.File(path / "data" / MAIN_FILE, "r") as f:
            assert np.isnan(f["episode_0/actions"][:]).all() and f["episode_0/truncations"][-1]
        back = import_minari(path, tmp_path / "back" / "GiveWay", "GiveWay")
        ta, tb = st[:], back[:]
        assert set(ta.keys(True, True)) == set(tb.keys(True, True))
        for key in ta.keys(True, True):
            assert torch.equal(ta.get(key), tb.get(key)), key


# --- against the real minari package ----------------------------------------------------------
@pytest.fixture(scope="module")
def minari():
    """The real package, from the dev extra (minari 0.5 needs Python >= 3.11: older ones skip)."""
    if sys.version_info < (3, 11):
        pytest.skip("minari 0.5 needs Python >= 3.11")
    import minari

    return minari


def episode_buffers(minari, ds):
    """The episodes of a loaded dataset as Minari's own EpisodeBuffers (seeds from the episode metadata)."""
    from minari.data_collector import EpisodeBuffer

    metas = ds.storage.get_episode_metadata(ds.episode_indices)
    return [EpisodeBuffer(seed=m.get("seed"), observations=ep.observations, actions=ep.actions, rewards=ep.rewards,
                          terminations=ep.terminations, truncations=ep.truncations, infos=ep.infos)
            for ep, m in zip(ds.iterate_episodes(), metas, strict=True)]


def quietly(fn, *args, **kwargs):
    """Minari warns about every unset author / env / eval env field; these tests set none of them."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return fn(*args, **kwargs)


class TestMinariPackage:
    """Exports loaded by ``minari.load_dataset``, datasets written by minari's own API imported."""

    def test_load_dataset_reads_every_episode(self, storage, tmp_path, monkeypatch, minari):
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
        export_minari(storage, tmp_path)
        assert minari_io.MINARI_VERSION in minari.supported_dataset_versions
        assert list(minari.list_local_datasets()) == ["dell-merge-v0"]
        ds = minari.load_dataset("dell-merge-v0")
        assert (ds.id, ds.total_episodes, ds.total_steps) == ("dell-merge-v0", 2, len(storage))
        assert ds.observation_space == spaces.Dict({
            "bev": spaces.Box(0, 255, (7, 16, 16), np.uint8), "ego": spaces.Box(-np.inf, np.inf, (E,), np.float32),
            "objects": spaces.Box(-np.inf, np.inf, (4, 10), np.float32)})
        assert ds.action_space == spaces.Box(np.array([-8.0, -0.7], np.float32), np.array([4.0, 0.7], np.float32))
        frames = storage[:]
        episodes = list(ds.iterate_episodes())
        metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
        assert len(episodes) == len(storage.episode_spans()) == 2
        for ep, meta, (episode, start, end), seed in zip(episodes, metas, storage.episode_spans(),
                                                         storage.meta["seeds"], strict=True):
            t = end - start
            assert len(ep) == t and meta["seed"] == seed and meta["total_steps"] == t
            for name in ("bev", "objects", "ego"):
                obs, stored = ep.observations[name], frames["obs", name][start:end].numpy()
                assert obs.dtype == stored.dtype and obs.shape == (t + 1, *stored.shape[1:]), name
                np.testing.assert_array_equal(obs[:t], stored)
                np.testing.assert_array_equal(obs[t], stored[-1])  # the final observation: the last frame again
            assert all(ds.observation_space.contains({k: v[i] for k, v in ep.observations.items()}) for i in (0, t))
            np.testing.assert_array_equal(ep.actions, frames["action"][start:end].numpy())
            np.testing.assert_array_equal(ep.rewards, frames["next", "reward"][start:end, 0].numpy())
            np.testing.assert_array_equal(ep.terminations, frames["next", "terminated"][start:end, 0].numpy())
            np.testing.assert_array_equal(ep.truncations, frames["next", "truncated"][start:end, 0].numpy())
            assert ep.terminations.dtype == ep.truncations.dtype == bool and ep.rewards.dtype == np.float32
            assert (ep.infos["episode"] == episode).all()
            np.testing.assert_array_equal(ep.infos["expert"]["target_speed"][:t],
                                          frames["expert", "target_speed"][start:end].numpy())
            np.testing.assert_array_equal(ep.infos["aux"]["boxes"][:t], frames["aux", "boxes"][start:end].numpy())

    def test_round_trip_through_minari_is_exact(self, storage, tmp_path, monkeypatch, minari):
        """storage → export → minari.load_dataset → minari.create_dataset_from_buffers → import."""
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
        ds = minari.load_dataset(export_minari(storage, tmp_path).name)
        copy = quietly(minari.create_dataset_from_buffers, "dell/merge-copy-v1", episode_buffers(minari, ds),
                       observation_space=ds.observation_space, action_space=ds.action_space)
        assert copy.storage.metadata["minari_version"] == minari.__version__ and "dell_rl" not in copy.storage.metadata
        # every frame, key, dtype, episode id and seed survives Minari's own rewrite ...
        data_only = import_minari(tmp_path / "dell" / "merge-copy-v1", tmp_path / "st1" / "Merge", "Merge")
        assert_storages_identical(storage, data_only, ("ability", "frames", "episodes", "episode_ids",
                                                       "episode_lengths", "seeds", "keys"))
        # ... and the storage's meta.json with the export's metadata entry carried along
        copy.storage.update_metadata({"dell_rl": ds.storage.metadata["dell_rl"]})
        assert_identical(storage, import_minari(tmp_path / "dell" / "merge-copy-v1", tmp_path / "st2" / "Merge", "Merge"))

    def test_import_a_data_collector_recording(self, tmp_path, monkeypatch, minari):
        """minari.DataCollector around a dell env; the import needs no key map."""
        import gymnasium as gym

        from dell_rl.envs import env_id

        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
        env = minari.DataCollector(gym.make(env_id("Merge"), config=SMALL))
        recorded = []
        for seed, steps in ((5, 6), (6, 4)):
            obs, _ = env.reset(seed=seed)
            frames = []
            for _ in range(steps):
                action = obs["expert"]["action"]
                nxt, reward, terminated, truncated, _ = env.step(action)
                frames.append((obs, action, reward, terminated))
                obs = nxt
            recorded.append(frames)
        quietly(env.create_dataset, "dell-recorded-v0", algorithm_name="dell-rl expert", description="test")
        env.close()
        st = import_minari(tmp_path / "dell-recorded-v0", tmp_path / "st" / "Merge", "Merge")
        assert st.episode_ids == [0, 1] and st.meta["seeds"] == [5, 6] and st.meta["episode_lengths"] == [6, 4]
        td = st[:]
        contract = [k for k in minari_io.COLLECTOR_KEY_MAP if k.split("/")[0] in ("obs", "expert", "aux")]
        assert {k for k in contract if tuple(k.split("/")) in td.keys(True, True)} == set(contract)
        rows = [f for frames in recorded for f in frames]
        for i, (obs, action, reward, terminated) in enumerate(rows):
            for key in contract:
                group, name = key.split("/")
                np.testing.assert_array_equal(td[group, name][i].numpy(), obs[group][name], err_msg=key)
            np.testing.assert_array_equal(td["action"][i].numpy(), action)
            assert td["next", "reward"][i, 0].item() == pytest.approx(reward)
            assert td["next", "terminated"][i, 0].item() == terminated
        assert td["next", "truncated"].flatten().tolist() == [False] * 5 + [True] + [False] * 3 + [True]
        assert td["next", "done"].flatten().tolist() == td["next", "truncated"].flatten().tolist()
        assert td["step"].tolist() == [*range(6), *range(4)] and (td["task"] == keys.task_id("Merge")).all()
        assert td["obs", "bev"].dtype == torch.uint8 and td["expert", "target_speed"].dtype == torch.float32

    def test_scalar_bounds_do_not_load(self, minari):
        """Why the export writes full low / high arrays: Minari rebuilds a Box from np.array(low) and
        gymnasium refuses a 0-d low for a shaped Box. If this starts to pass, scalar bounds would do."""
        from minari.serialization import deserialize_space

        with pytest.raises(ValueError, match="low.shape"):
            deserialize_space(json.dumps({"type": "Box", "dtype": "uint8", "shape": [7, 4, 4], "low": 0, "high": 255}))


class TestImport:
    @pytest.mark.parametrize("where", ["dataset", "data", "file"])
    def test_hand_written_dataset(self, tmp_path, where):
        ds = minari_dataset(tmp_path / "root")
        src = {"dataset": ds, "data": ds / "data", "file": ds / "data" / MAIN_FILE}[where]
        st = import_minari(src, tmp_path / "st" / "Overtake", "Overtake")
        assert st.episode_ids == [0, 1] and st.meta["episode_lengths"] == [4, 3] and st.meta["seeds"] == [7, -1]
        assert st.meta["complete"] and st.meta["minari_dataset_id"] == "test-drive-v0"
        td = st[:]
        assert set(td.keys(True, True)) == {
            ("obs", "bev"), ("obs", "objects"), ("obs", "ego"), ("expert", "waypoints"),
            ("expert", "target_speed"), ("expert", "action"), "action", ("next", "reward"), ("next", "done"),
            ("next", "terminated"), ("next", "truncated"), "task", "episode", "step", "source"}
        with h5py.File(ds / "data" / MAIN_FILE, "r") as f:
            ep0 = f["episode_0"]
            # the final observation and the final info are dropped; info t goes with observation t
            np.testing.assert_array_equal(td["obs", "ego"][:4].numpy(), ep0["observations/ego"][:4])
            np.testing.assert_array_equal(td["expert", "waypoints"][:4].numpy(), ep0["infos/expert/waypoints"][:4])
            np.testing.assert_array_equal(td["expert", "waypoints"][4:].numpy(),
                                          f["episode_1/infos/expert/waypoints"][:3])
            np.testing.assert_allclose(td["next", "reward"][:4, 0].numpy(), ep0["rewards"][:])
        assert td["obs", "objects"].dtype == torch.float32  # cast from float64 to the contract's dtype
        assert td["expert", "target_speed"].dtype == torch.float32 and td["next", "reward"].shape == (7, 1)
        assert td["next", "done"].flatten().tolist() == [False, False, False, True, False, False, True]
        assert td["step"].tolist() == [0, 1, 2, 3, 0, 1, 2] and td["episode"].tolist() == [0] * 4 + [1] * 3
        assert (td["task"] == keys.task_id("Overtake")).all() and (td["source"] == 0).all()

    def test_episode_ids_from_infos(self, tmp_path):
        ds = minari_dataset(tmp_path, infos_len=None, episodes=((0, 4, None), (1, 3, None)))
        with h5py.File(ds / "data" / MAIN_FILE, "a") as f:
            f["episode_0/infos/episode"] = np.full(5, 41)
            f["episode_1/infos/episode"] = np.full(4, 17.0)  # whole numbers as floats are read too
        st = import_minari(ds, tmp_path / "st" / "Merge", "Merge")
        assert st.episode_ids == [41, 17] and st[:]["episode"].tolist() == [41] * 4 + [17] * 3
        skipped = import_minari(ds, tmp_path / "st2" / "Merge", "Merge", key_map={"episode": None})
        assert skipped.episode_ids == [0, 1]

    def test_infos_of_length_t(self, tmp_path):
        ds = minari_dataset(tmp_path, infos_len=None, episodes=((0, 4, None),), **{
            "infos/expert/waypoints": np.arange(80, dtype=np.float32).reshape(4, 10, 2),
            "infos/expert/target_speed": np.arange(4, dtype=np.float32)})
        st = import_minari(ds, tmp_path / "st" / "Merge", "Merge")
        assert st[:]["expert", "target_speed"].tolist() == [0.0, 1.0, 2.0, 3.0]
        assert st[:]["expert", "waypoints"][3, 9].tolist() == [78.0, 79.0]

    def test_json_string_infos(self, tmp_path):
        """Recent Minari stores infos as one JSON string per step; those are read too."""
        t = 3
        rows = [json.dumps({"expert": {"waypoints": np.full((10, 2), k).tolist(), "target_speed": k + 0.5},
                            "speed": 1.0}) for k in range(t + 1)]
        ds = minari_dataset(tmp_path, episodes=((0, t, None),),
                            skip=("infos/expert/waypoints", "infos/expert/target_speed", "infos/expert/action",
                                  "infos/speed", "infos/crashed"))
        with h5py.File(ds / "data" / MAIN_FILE, "a") as f:
            f["episode_0"].create_dataset("infos", data=rows, dtype=h5py.string_dtype())
        td = import_minari(ds, tmp_path / "st" / "Merge", "Merge")[:]
        assert td["expert", "target_speed"].tolist() == [0.5, 1.5, 2.5]
        assert td["expert", "waypoints"].dtype == torch.float32 and td["expert", "waypoints"][2, 0, 0] == 2.0
        assert ("expert", "action") not in td.keys(True)

    def test_key_map(self, tmp_path):
        names = {"observations/bev": "observations/camera_bev", "observations/ego": "observations/vehicle",
                 "infos/expert/waypoints": "infos/expert_waypoints",
                 "infos/expert/target_speed": "infos/expert_target_speed"}
        ds = minari_dataset(tmp_path, names=names)
        with pytest.raises(StorageError, match="key_map"):
            import_minari(ds, tmp_path / "st" / "Merge", "Merge")
        key_map = {"obs/bev": "observations/camera_bev", "obs/ego": "observations/vehicle",
                   "expert/waypoints": "infos/expert_waypoints", "expert/target_speed": "infos/expert_target_speed",
                   "expert/action": None}
        td = import_minari(ds, tmp_path / "st" / "Merge", "Merge", key_map=key_map)[:]
        assert td["obs", "bev"].shape == (7, 7, 8, 8) and ("expert", "action") not in td.keys(True)
        with h5py.File(ds / "data" / MAIN_FILE, "r") as f:
            np.testing.assert_array_equal(td["obs", "ego"][:4].numpy(), f["episode_0/observations/vehicle"][:4])

    def test_bad_key_maps(self, tmp_path):
        ds = minari_dataset(tmp_path)
        with pytest.raises(ValueError, match=r"unknown keys \['obs/lidar'\]; valid names: obs/bev"):
            import_minari(ds, tmp_path / "st" / "Merge", "Merge", key_map={"obs/lidar": "observations/lidar"})
        with pytest.raises(ValueError, match="cannot drop the required key 'obs/ego'"):
            import_minari(ds, tmp_path / "st" / "Merge", "Merge", key_map={"obs/ego": None})
        with pytest.raises(ValueError, match="path inside the episode group"):
            import_minari(ds, tmp_path / "st" / "Merge", "Merge", key_map={"obs/ego": "/episode_0/x"})
        assert leftovers(tmp_path) == ["test-drive-v0"]


class TestErrors:
    """Every bad input raises an error naming the file, the episode and the fix, and writes nothing."""

    def import_fails(self, src, tmp_path, match, exc=StorageError, ability="Merge"):
        out = tmp_path / "out"
        with pytest.raises(exc, match=match):
            import_minari(src, out / ability, ability)
        assert leftovers(out) == []

    def test_not_an_hdf5_file(self, tmp_path):
        (tmp_path / "d" / "data").mkdir(parents=True)
        (tmp_path / "d" / "data" / MAIN_FILE).write_text("not hdf5")
        self.import_fails(tmp_path / "d", tmp_path, rf"{MAIN_FILE} is not an HDF5 file")

    def test_no_dataset(self, tmp_path):
        self.import_fails(tmp_path / "nothing", tmp_path, "no Minari dataset at .*pass the dataset directory",
                          exc=FileNotFoundError)

    def test_no_episode_groups(self, tmp_path):
        with h5py.File(tmp_path / "x.hdf5", "w") as f:
            f.create_dataset("observations", data=np.zeros(3))
        self.import_fails(tmp_path / "x.hdf5", tmp_path, r"x.hdf5 holds no episode groups \(episode_<id>\)")

    def test_required_key_missing_lists_the_episode(self, tmp_path):
        ds = minari_dataset(tmp_path, skip=("infos/expert/target_speed",))
        self.import_fails(ds, tmp_path, r"main_data.hdf5: episode_0 lacks expert/target_speed \(at "
                          r"'infos/expert/target_speed'\); pass key_map(.|\n)*observations/bev \[5, 7, 8, 8\] float32")

    def test_shapes_differ_between_episodes(self, tmp_path):
        root = tmp_path / "d"
        root.mkdir()
        with h5py.File(root / MAIN_FILE, "w") as f:
            write_episode(f, 0)
            write_episode(f, 1, **{"observations/bev": np.zeros((5, 7, 16, 16), np.float32)})
        self.import_fails(root, tmp_path, r"episode_1 differs from episode_0 .*obs/bev: \[7, 16, 16\] vs \[7, 8, 8\]")

    def test_optional_key_only_in_some_episodes(self, tmp_path):
        root = tmp_path / "d"
        root.mkdir()
        with h5py.File(root / MAIN_FILE, "w") as f:
            write_episode(f, 0)
            write_episode(f, 1, skip=("infos/expert/action",))
        self.import_fails(root, tmp_path, r"episode_1 differs .*expert/action: absent vs \[2\]")

    @pytest.mark.parametrize("path, length, match", [
        ("infos/expert/waypoints", 7, r"episode_0: 'infos/expert/waypoints' \(expert/waypoints\) has 7 entries, "
                                      r"expected 4 \(one per step\) or 5"),
        ("observations/ego", 3, r"'observations/ego' \(obs/ego\) has 3 entries"),
        ("rewards", 5, r"'rewards' \(next/reward\) has 5 entries, expected 4 \(one per step\):"),
    ])
    def test_length_mismatch(self, tmp_path, path, length, match):
        shape = {"infos/expert/waypoints": (10, 2), "observations/ego": (E,), "rewards": ()}[path]
        ds = minari_dataset(tmp_path, episodes=((0, 4, None),), **{path: np.zeros((length, *shape), np.float32)})
        self.import_fails(ds, tmp_path, match)

    def test_total_steps_attribute_disagrees(self, tmp_path):
        ds = minari_dataset(tmp_path, episodes=((0, 4, None),))
        with h5py.File(ds / "data" / MAIN_FILE, "a") as f:
            f["episode_0"].attrs["total_steps"] = 9
        self.import_fails(ds, tmp_path, "total_steps attribute says 9 steps but 'actions' has 4")

    def test_contract_shape(self, tmp_path):
        ds = minari_dataset(tmp_path, **{"observations/ego": np.zeros((5, 8), np.float32)}, episodes=((0, 4, None),))
        self.import_fails(ds, tmp_path, r"'observations/ego': obs/ego has per-frame shape \[8\], the contract needs \[" + str(E) + r"\]")

    def test_class_index_target_speed_of_contract_v2(self, tmp_path):
        ds = minari_dataset(tmp_path, **{"infos/expert/target_speed": np.full(5, 3, np.int64)}, episodes=((0, 4, None),))
        self.import_fails(ds, tmp_path, r"episode_0: 'infos/expert/target_speed' \(expert/target_speed\): "
                          r"expert/target_speed is int64; since key contract v3 it holds the expert's target "
                          r"speed in m/s")

    def test_negative_target_speed(self, tmp_path):
        ds = minari_dataset(tmp_path, **{"infos/expert/target_speed": np.full(5, -1.0)}, episodes=((0, 4, None),))
        self.import_fails(ds, tmp_path, "finite speeds >= 0 m/s")

    def test_episode_id_changes_within_an_episode(self, tmp_path):
        ds = minari_dataset(tmp_path, **{"infos/episode": np.array([3, 3, 4, 4, 4])}, episodes=((0, 4, None),))
        self.import_fails(ds, tmp_path, r"episode_0: 'infos/episode' \(episode\) must hold the same integer episode "
                          r"id at every step, found \[3, 4\]; fix it or skip it with key_map")

    def test_non_integer_step(self, tmp_path):
        ds = minari_dataset(tmp_path, **{"infos/step": np.full(5, 0.5)}, episodes=((0, 4, None),))
        self.import_fails(ds, tmp_path, r"'infos/step' \(step\) holds non-integer values; it must be int64")

    def test_unknown_ability_and_existing_storage(self, tmp_path, storage):
        ds = minari_dataset(tmp_path / "src")
        with pytest.raises(ValueError, match="unknown ability"):
            import_minari(ds, tmp_path / "out" / "Flying", "Flying")
        with pytest.raises(StorageError, match="already exists and is not empty"):
            import_minari(ds, storage.root, "Merge")
        assert TaskStorage.open(storage.root).meta["frames"] == len(storage)

    def test_ability_must_match_an_export(self, storage, tmp_path):
        path = export_minari(storage, tmp_path / "m")
        self.import_fails(path, tmp_path, "exported from a 'Merge' task storage; import it with ability 'Merge'",
                          ability="TSign")

    def test_export_refuses_existing_and_bad_ids(self, storage, tmp_path):
        export_minari(storage, tmp_path, dataset_id="a-v0")
        with pytest.raises(StorageError, match="already exists; delete it or choose another dataset id"):
            export_minari(storage, tmp_path, dataset_id="a-v0")
        with pytest.raises(ValueError, match="not a Minari id"):
            export_minari(storage, tmp_path, dataset_id="no version")
        assert leftovers(tmp_path) == ["a-v0"]

    def test_failed_export_leaves_nothing(self, storage, tmp_path, monkeypatch):
        def boom(*args, **kwargs):
            raise OSError("disk full")

        monkeypatch.setattr(minari_io, "_write_episode", boom)
        with pytest.raises(OSError, match="disk full"):
            export_minari(storage, tmp_path / "m")
        assert leftovers(tmp_path / "m") == []

    def test_failed_import_leaves_nothing(self, tmp_path, monkeypatch):
        ds = minari_dataset(tmp_path / "src")
        calls = []

        def second_fails(self, *args, **kwargs):
            calls.append(1)
            if len(calls) == 2:
                raise OSError("disk full")
            return original(self, *args, **kwargs)

        original = TaskStorage.append
        monkeypatch.setattr(TaskStorage, "append", second_fails)
        with pytest.raises(OSError, match="disk full"):
            import_minari(ds, tmp_path / "out" / "Merge", "Merge")
        assert leftovers(tmp_path / "out") == []

    def test_h5py_missing(self, tmp_path, monkeypatch):
        monkeypatch.setitem(sys.modules, "h5py", None)
        with pytest.raises(ImportError, match=r"pip install 'dell-rl\[minari\]'"):
            import_minari(tmp_path, tmp_path / "out" / "Merge", "Merge")
        with pytest.raises(ImportError, match="needs h5py"):
            export_minari(tmp_path, tmp_path / "m")


class TestCli:
    def test_export_then_import(self, storage, tmp_path, capsys):
        assert main(["data", "export-minari", str(storage.root), str(tmp_path / "m"), "--dataset-id", "drive-v1"]) == 0
        assert "wrote Minari dataset" in capsys.readouterr().out
        assert main(["data", "import-minari", str(tmp_path / "m" / "drive-v1"), str(tmp_path / "st" / "Merge"),
                     "--ability", "Merge"]) == 0
        assert f"Merge: {len(storage)} frames, 2 episodes" in capsys.readouterr().out
        assert_identical(storage, TaskStorage.open(tmp_path / "st" / "Merge"))

    def test_import_with_key_map(self, tmp_path, capsys):
        ds = minari_dataset(tmp_path, names={"observations/bev": "observations/camera"})
        key_map = json.dumps({"obs/bev": "observations/camera"})
        assert main(["data", "import-minari", str(ds), str(tmp_path / "a" / "Merge"), "--ability", "Merge",
                     "--key-map", key_map]) == 0
        (tmp_path / "map.json").write_text(key_map)
        assert main(["data", "import-minari", str(ds), str(tmp_path / "b" / "Merge"), "--ability", "Merge",
                     "--key-map", str(tmp_path / "map.json")]) == 0
        assert "Merge: 7 frames, 2 episodes" in capsys.readouterr().out

    def test_errors(self, tmp_path, capsys):
        ds = minari_dataset(tmp_path, names={"observations/bev": "observations/camera"})
        assert main(["data", "import-minari", str(ds), str(tmp_path / "a" / "Merge"), "--ability", "Merge"]) == 2
        err = capsys.readouterr().err
        assert "dell data: error:" in err and "episode_0 lacks obs/bev" in err and "--key-map" in err
        assert main(["data", "import-minari", str(ds), str(tmp_path / "a" / "Merge"), "--ability", "Merge",
                     "--key-map", "{not json"]) == 2
        assert "--key-map is not valid JSON" in capsys.readouterr().err
        assert main(["data", "import-minari", str(ds), str(tmp_path / "a" / "Merge"), "--ability", "Merge",
                     "--key-map", '{"obs/lidar": "x"}']) == 2
        assert "unknown keys ['obs/lidar']" in capsys.readouterr().err
        assert main(["data", "export-minari", str(tmp_path / "none"), str(tmp_path / "m")]) == 2
        assert "no task storage" in capsys.readouterr().err
        assert not (tmp_path / "a").exists() or leftovers(tmp_path / "a") == []
