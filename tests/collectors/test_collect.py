"""Collection: the TorchRL env factory, collect_task into task storages, resume, a killed run."""

import json
import pickle
import signal
import subprocess

import pytest
import torch
from collect_helpers import SMALL, SMALL_JSON
from kill_helpers import DELL, dell, dell_popen, kill_when
from torchrl.envs.utils import check_env_specs

from dell_rl.cli import main
from dell_rl.collectors import EnvFactory, collect_task, expert_policy, task_frames
from dell_rl.collectors.collect import PAPER_FRAMES, ROUTES_PER_SEED
from dell_rl.data import keys
from dell_rl.data.storage import META_FILE, TaskStorage, read_meta
from dell_rl.envs.seeds import is_eval_seed, train_seeds


def _assert_consistent(root):
    """Counts of the storage agree with meta.json; episodes are whole and unique."""
    meta = read_meta(root)
    st = TaskStorage.open(root)
    frames = st[:]
    assert len(st) == meta["frames"] == frames.shape[0] == sum(meta["episode_lengths"])
    assert len(set(meta["episode_ids"])) == meta["episodes"] == len(meta["episode_ids"])
    ep = frames[keys.EPISODE]
    for e, n in zip(meta["episode_ids"], meta["episode_lengths"], strict=True):
        sel = frames[ep == e]
        assert sel.shape[0] == n
        assert torch.equal(sel[keys.STEP], torch.arange(n))
        assert bool(sel["next", "done"][-1]) and not sel["next", "done"][:-1].any()
    assert all(not is_eval_seed(s) for s in meta["seeds"])
    assert meta["seeds"] == [train_seeds(meta["ability"], 1, start=e)[0] for e in meta["episode_ids"]]
    return st


class TestEnvFactory:
    def test_check_env_specs_and_contract_shapes(self):
        env = EnvFactory("TSign", SMALL, envs=2)()
        check_env_specs(env)
        td = env.rollout(3)
        assert td.shape == (2, 3)
        for key in (keys.TASK, keys.EPISODE, keys.STEP):
            assert td[key].shape == (2, 3) and td[key].dtype == torch.int64, key
        assert td[keys.EXPERT_TARGET_SPEED].shape == (2, 3) and td[keys.EXPERT_TARGET_SPEED].dtype == torch.float32
        assert td[keys.STEP].tolist() == [[0, 1, 2]] * 2 and int(td[keys.TASK][0, 0]) == keys.task_id("TSign")
        assert td[keys.OBS_BEV].shape == (2, 3, 7, 16, 16)
        env.close()

    def test_picklable_and_route_schedule(self):
        make = pickle.loads(pickle.dumps(EnvFactory("Merge", SMALL, route_start=5, route_stride=6, envs=2)))
        env = make()
        assert [env.reset()[keys.EPISODE].tolist() for _ in range(3)] == [[5, 6], [11, 12], [17, 18]]
        env.close()

    def test_partial_reset_moves_only_the_done_sub_env_to_its_next_route(self):
        env = EnvFactory("Merge", SMALL, route_start=0, route_stride=3, envs=3)()
        td = env.rollout(400, expert_policy(), break_when_any_done=False)
        for i in range(3):
            routes = list(dict.fromkeys(td[keys.EPISODE][i].tolist()))
            assert routes == list(range(i, i + 3 * len(routes), 3))
            for r in routes:  # each episode is whole inside its row, steps from 0
                steps = td[keys.STEP][i][td[keys.EPISODE][i] == r]
                assert torch.equal(steps, torch.arange(len(steps)))
        env.close()

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="unknown ability"):
            EnvFactory("Parking")
        with pytest.raises(ValueError, match="envs must be an integer"):
            EnvFactory("Merge", envs=0)
        with pytest.raises(ValueError, match="would share routes"):
            EnvFactory("Merge", envs=4, route_stride=2)


def test_task_frames_follow_paper_proportions():
    assert list(PAPER_FRAMES) == list(keys.ABILITIES)
    assert [task_frames(a, 0.001) for a in keys.ABILITIES] == [184, 146, 92, 78, 11]


class TestCollectTask:
    def test_one_worker_storage_and_resume(self, tmp_path):
        st = collect_task("Merge", 150, tmp_path, workers=1, seed=1, progress=False,
                          env_config=SMALL, steps_per_batch=64)
        st = _assert_consistent(tmp_path / "Merge")
        assert len(st) >= 150 and st.meta["complete"]
        assert st.meta["episode_ids"][0] == ROUTES_PER_SEED  # seed 1's block of routes
        frames = st[:]
        assert torch.equal(frames[keys.ACTION], frames[keys.EXPERT_ACTION])  # the expert drove
        assert (frames[keys.SOURCE] == 0).all() and (frames[keys.ROUND] == 0).all()
        assert frames[keys.EXPERT_TARGET_SPEED].shape == (len(st),)
        first = st.meta["episode_ids"]
        # a second round continues on new routes: no episode twice
        st = collect_task("Merge", len(st) + 100, tmp_path, workers=1, seed=1, resume=True,
                          progress=False, env_config=SMALL, steps_per_batch=64)
        st = _assert_consistent(tmp_path / "Merge")
        assert st.meta["episode_ids"][: len(first)] == first and len(st.meta["rounds"]) == 2
        assert set(st[:][keys.ROUND].tolist()) == {0, 1}

    def test_refuses_existing_and_other_config(self, tmp_path):
        collect_task("Merge", 10, tmp_path, progress=False, env_config=SMALL)
        with pytest.raises(Exception, match="already holds a task storage"):
            collect_task("Merge", 10, tmp_path, progress=False, env_config=SMALL)
        with pytest.raises(Exception, match="another env config"):
            collect_task("Merge", 500, tmp_path, resume=True, progress=False, env_config={})

    def test_two_workers(self, tmp_path):
        st = collect_task("Merge", 300, tmp_path, workers=2, progress=False, env_config=SMALL,
                          steps_per_batch=64)
        st = _assert_consistent(tmp_path / "Merge")
        assert len(st) >= 300 and st.meta["rounds"][0]["workers"] == 2
        rec = st.meta["rounds"][0]
        # the speed record: startup until the first batch, steady rate after it
        assert 0 < rec["startup_s"] < rec["wall_time"] and rec["steady_env_steps_per_s"] > 0
        assert rec["env_steps"] >= len(st)


    def test_two_workers_with_several_envs_each(self, tmp_path):
        st = collect_task("TSign", 400, tmp_path, workers=2, envs_per_worker=2, progress=False,
                          env_config=SMALL, steps_per_batch=40)
        st = _assert_consistent(tmp_path / "TSign")
        rec = st.meta["rounds"][0]
        assert rec["workers"] == 2 and rec["envs_per_worker"] == 2
        # routes are committed in order, whichever sub-env finished first: the storage is the
        # one a single worker of 3 sub-envs writes, frame for frame
        assert st.meta["episode_ids"] == list(range(st.meta["episodes"]))
        one = collect_task("TSign", 400, tmp_path / "one", workers=1, envs_per_worker=3,
                           progress=False, env_config=SMALL, steps_per_batch=40)
        assert one.meta["episode_ids"] == st.meta["episode_ids"]
        assert one.meta["next_route"] == st.meta["next_route"] == st.meta["episodes"]
        assert (one[:] == st[:]).all()

    def test_lockstep_envs_are_deterministic(self, tmp_path):
        runs = [collect_task("Merge", 250, tmp_path / str(i), envs_per_worker=3, progress=False,
                             env_config=SMALL, steps_per_batch=30) for i in range(2)]
        for i, st in enumerate(runs):
            _assert_consistent(tmp_path / str(i) / "Merge")
            assert st.meta["rounds"][0]["envs_per_worker"] == 3
        a, b = (st[:] for st in runs)
        assert runs[0].meta["episode_ids"] == runs[1].meta["episode_ids"]
        assert (a == b).all()

    def test_a_failed_commit_stops_the_round_with_its_error(self, tmp_path, monkeypatch):
        def broken(self, frames, episodes, next_route=None):
            raise OSError("disk full (simulated)")

        monkeypatch.setattr(TaskStorage, "append", broken)
        with pytest.raises(OSError, match="disk full"):
            collect_task("Merge", 2000, tmp_path, progress=False, env_config=SMALL, steps_per_batch=64)


def test_kill_then_resume(tmp_path):
    """SIGKILL mid-collection: the storage opens, agrees with meta.json, --resume completes it."""
    args = ["collect", "--ability", "Merge", "--frames", "5000", "--out", str(tmp_path),
            "--env-config", SMALL_JSON, "--steps-per-batch", "32", "--no-progress"]
    proc = dell_popen(*args)
    meta = tmp_path / "Merge" / META_FILE
    # land somewhere inside the batch / commit after the second episode's
    kill_when(proc, lambda: meta.exists() and read_meta(tmp_path / "Merge")["episodes"] >= 2,
              timeout=120, settle=0.3, what="the second committed episode")
    assert proc.returncode == -signal.SIGKILL
    st = _assert_consistent(tmp_path / "Merge")
    killed = st.meta["episode_ids"]
    assert not st.meta["complete"] and len(st) < 5000
    target = len(st) + 150
    args[args.index("--frames") + 1] = str(target)
    out = dell(*args, "--resume")
    assert out.returncode == 0, out.stderr
    st = _assert_consistent(tmp_path / "Merge")
    assert len(st) >= target and st.meta["complete"]
    assert st.meta["episode_ids"][: len(killed)] == killed


def test_two_worker_collection_exits(tmp_path):
    """A 2-worker `dell collect` exits by itself once its storage is written.

    The MultiAsyncCollector's SharedMemWeightSyncScheme outlived collector.shutdown(); its
    __del__ at interpreter exit put "stop" on an mp.Queue, whose feeder thread cannot start
    during finalisation, and the process hung there forever (`make demo`'s `dell collect`).
    """
    args = ["collect", "--ability", "Merge", "--frames", "300", "--workers", "2",
            "--out", str(tmp_path), "--env-config", SMALL_JSON, "--steps-per-batch", "64",
            "--no-progress"]
    try:
        out = subprocess.run([*DELL, *args], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        meta = tmp_path / "Merge" / META_FILE
        written = meta.exists() and read_meta(tmp_path / "Merge")["complete"]
        pytest.fail(f"dell collect --workers 2 did not exit within 60 s (storage complete: {written})")
    assert out.returncode == 0, out.stderr[-3000:]
    st = _assert_consistent(tmp_path / "Merge")
    assert len(st) >= 300 and st.meta["complete"] and st.meta["rounds"][0]["workers"] == 2


class TestCli:
    def test_collect_and_info(self, tmp_path, capsys):
        assert main(["collect", "--ability", "GiveWay", "--frames", "20", "--out", str(tmp_path),
                     "--env-config", SMALL_JSON, "--no-progress"]) == 0
        out = capsys.readouterr().out
        assert "GiveWay:" in out and "frames/s" in out
        assert main(["data", "info", str(tmp_path)]) == 0
        out = capsys.readouterr().out
        assert "GiveWay:" in out and "expert/target_speed  float32  []" in out and "on disk" in out
        assert main(["data", "info", str(tmp_path / "GiveWay"), "--json"]) == 0
        data = json.loads(capsys.readouterr().out)
        assert data["ability"] == "GiveWay" and data["frames"] >= 20
        assert data["keys"]["obs/bev"] == {"shape": [7, 16, 16], "dtype": "uint8"}
        # an existing storage without --resume: a clear error, exit code 2
        assert main(["collect", "--ability", "GiveWay", "--frames", "20", "--out", str(tmp_path),
                     "--env-config", SMALL_JSON, "--no-progress"]) == 2
        assert "--resume" in capsys.readouterr().err

    def test_info_errors(self, tmp_path, capsys):
        assert main(["data", "info", str(tmp_path)]) == 2
        assert "no task storage" in capsys.readouterr().err
        (tmp_path / "Merge").mkdir()
        (tmp_path / "Merge" / META_FILE).write_text("{")
        assert main(["data", "info", str(tmp_path)]) == 2
        assert "truncated or corrupted" in capsys.readouterr().err

    def test_parser(self):
        from dell_rl.cli import build_parser

        a = build_parser().parse_args(["collect", "--all", "--scale", "0.1", "--out", "d"])
        assert a.all and a.scale == 0.1 and a.workers == 1 and not a.resume


def test_collect_a_study_config_with_overrides(tmp_path, capsys):
    """``dell collect --config C --set ...`` collects what ``dell task --config C --set ...`` reads."""
    import yaml

    from dell_rl.collectors.env_factory import config_hash
    from dell_rl.study.config import load_config

    config = tmp_path / "two.yaml"  # the tiny config on two abilities
    config.write_text(yaml.safe_dump({**load_config("tiny").to_dict(), "abilities": ["Merge", "GiveWay"]}))
    out = tmp_path / "gw16"
    sets = [f"data.dir={out}", "data.min_frames=20", "data.scale=0.0001",
            "data.env.observation.bev_size=16", "data.env.observation.semantic_stride=2"]
    args = ["collect", "--config", str(config), "--no-progress"] + [a for s in sets for a in ("--set", s)]
    assert main(args) == 0
    assert "GiveWay:" in capsys.readouterr().out
    cfg = load_config(config).override(sets)
    st = TaskStorage.open(out / "GiveWay")
    assert len(st) >= 20 and st.meta["complete"]
    assert st.meta["config_hash"] == config_hash(cfg.data.env)  # what the study checks
    assert tuple(st[0]["obs", "bev"].shape[-2:]) == (16, 16)
    assert main(["collect", "--ability", "GiveWay", "--out", str(tmp_path / "x"), "--set", "data.seed=1"]) == 2
    assert "--set overrides a study config: give --config" in capsys.readouterr().err
    assert main(["collect", "--config", "tiny", "--set", "data.sclae=1"]) == 2
    assert "sclae" in capsys.readouterr().err
