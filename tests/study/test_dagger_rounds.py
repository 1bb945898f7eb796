"""DAgger rounds on the tiny config: expert labels at the states the learner drove to."""

import dataclasses

import pytest
import torch

from dell_rl.data import keys
from dell_rl.data.storage import TaskStorage
from dell_rl.lifelong import Strategy
from dell_rl.modules import DrivingPolicy, ModelConfig, make_model
from dell_rl.study.config import load_config
from dell_rl.trainers import LifelongTrainer
from dell_rl.trainers.dagger import DaggerConfig, DaggerRounds


@pytest.mark.parametrize("value, message", [
    ({"Giveway": 20000}, "names 'Giveway'; abilities: EmgBrake"),
    ({"GiveWay": 0}, "ability_frames.GiveWay must be an int >= 1"),
    ({"GiveWay": 2.5}, "ability_frames.GiveWay must be an int >= 1"),
    ([20000], "must map abilities to frames"),
])
def test_ability_frames_refuses_what_it_cannot_use(value, message):
    """A misspelt ability or a count that is not a positive int is named in the error, not
    silently ignored (a misspelt name would otherwise fall back to ``frames``)."""
    with pytest.raises(ValueError, match=message):
        DaggerConfig.from_dict({"frames": 10000, "ability_frames": value})
    assert DaggerConfig.from_dict({"ability_frames": {"GiveWay": 7}}).frames_for("GiveWay") == 7


def test_a_round_labels_the_learners_states(tiny_config, tmp_path):
    cfg = load_config(tiny_config)
    torch.manual_seed(0)
    model = make_model(ModelConfig.from_size("tiny", architecture="baseline"), cfg.data.observation)
    rounds = DaggerRounds(DaggerConfig(enabled=True, rounds=1, frames=60, beta=0.3, keep_unfinished=True),
                          tmp_path, cfg.data.env)
    rec = rounds.run_round("Merge", 0, DrivingPolicy(model.eval()), progress=False)
    st = TaskStorage.open(tmp_path / "Merge")
    frames = st[:]
    source = frames[keys.SOURCE]
    assert len(st) == rec["frames"] >= 60 and rec["beta"] == 0.3
    assert rec["learner_frames"] == int((source == 1).sum()) > 0
    assert set(frames[keys.ROUND].tolist()) == {0}
    executed, expert = frames[keys.ACTION], frames[keys.EXPERT_ACTION]
    assert torch.equal(executed[source == 0], expert[source == 0])  # the expert drove these
    learner = executed[source == 1]
    assert not torch.allclose(learner, expert[source == 1])  # the learner drove these...
    assert torch.isfinite(frames[keys.EXPERT_WAYPOINTS][source == 1]).all()  # ...the expert labelled them
    # the routes are training routes of the DAgger block, never the expert collection's
    expert_eps = set(TaskStorage.open(cfg.data_dir / "Merge").episode_ids)
    assert not expert_eps & set(st.episode_ids)
    assert rec["episodes"] >= 1 and rec["success_rate"] is not None
    # the episodes still running when the round had its frames are kept, cut (keep_unfinished)
    meta = st.meta["rounds"][-1]
    assert meta["keep_unfinished"] and rec["cut_episodes"] == meta["cut_episodes"] >= 1
    assert meta["env_steps"] == rec["frames"]


def test_trainer_trains_on_the_aggregate(tiny_config, tmp_path):
    cfg = load_config(tiny_config)
    torch.manual_seed(0)
    model = make_model(ModelConfig.from_size("tiny", architecture="baseline"), cfg.data.observation)
    rounds = DaggerRounds(DaggerConfig(enabled=True, rounds=1, frames=60), tmp_path / "dagger", cfg.data.env)
    expert = TaskStorage.open(cfg.data_dir / "Merge")
    trainer = LifelongTrainer(model, Strategy(), dataclasses.replace(cfg.train, epochs=2),
                              dagger=rounds, progress=False)
    stats = trainer.train_task(0, "Merge", expert, [])
    added = len(TaskStorage.open(tmp_path / "dagger" / "Merge"))
    assert rounds.frames == added >= 60
    # aux + main epoch 1 on the expert frames, main epoch 2 on expert + DAgger frames
    assert stats["frames_seen"] == 2 * len(expert) + len(expert) + added


def test_joint_training_runs_each_round_on_every_ability(tiny_config, tmp_path):
    """Joint training with DAgger: every round drives each ability's training routes
    (``frames`` each, ``ability_frames`` where it names the ability), and the epochs after it
    train on all the aggregates at once."""
    from dell_rl.data.stream import ConcatFrames
    from dell_rl.lifelong import make_strategy

    cfg = load_config(tiny_config)
    torch.manual_seed(0)
    model = make_model(ModelConfig.from_size("tiny", architecture="baseline"), cfg.data.observation)
    rounds = DaggerRounds(DaggerConfig(enabled=True, rounds=1, frames=40, ability_frames={"EmgBrake": 300}),
                          tmp_path / "dagger", cfg.data.env)
    parts = {a: TaskStorage.open(cfg.data_dir / a) for a in ("Merge", "EmgBrake")}
    trainer = LifelongTrainer(model, make_strategy("joint"), dataclasses.replace(cfg.train, epochs=2),
                              dagger=rounds, progress=False)
    stats = trainer.train_task(0, "joint", ConcatFrames(list(parts.values())), [], parts=parts)
    added = {a: len(TaskStorage.open(tmp_path / "dagger" / a)) for a in parts}
    assert [r["ability"] for r in rounds.records] == ["Merge", "EmgBrake"]
    assert 40 <= added["Merge"] < 300 <= added["EmgBrake"] and rounds.frames == sum(added.values())
    expert = sum(len(p) for p in parts.values())
    assert stats["task_frames"] == expert + sum(added.values())
    assert stats["frames_seen"] == 2 * expert + expert + sum(added.values())


def test_an_interrupted_round_is_redone_on_the_same_routes(tiny_config, tmp_path):
    cfg = load_config(tiny_config)
    torch.manual_seed(0)
    model = make_model(ModelConfig.from_size("tiny", architecture="baseline"), cfg.data.observation)
    dcfg = DaggerConfig(enabled=True, rounds=2, frames=40, beta=0.5)
    first = DaggerRounds(dcfg, tmp_path, cfg.data.env)
    first.run_round("Merge", 0, DrivingPolicy(model.eval()), progress=False)
    state = first.state_dict()  # the checkpoint after round 0
    first.run_round("Merge", 1, DrivingPolicy(model.eval()), progress=False)
    done = TaskStorage.open(tmp_path / "Merge")
    episodes, frames = done.episode_ids, done[:][keys.ACTION]
    # resume from the checkpoint taken before round 1: round 1's frames are dropped, then redone
    resumed = DaggerRounds(dcfg, tmp_path, cfg.data.env)
    resumed.load_state_dict(state)
    assert len(TaskStorage.open(tmp_path / "Merge")) == state["records"][0]["frames"]
    resumed.run_round("Merge", 1, DrivingPolicy(model.eval()), progress=False)
    again = TaskStorage.open(tmp_path / "Merge")
    assert again.episode_ids == episodes
    assert torch.equal(again[:][keys.ACTION], frames)


def test_a_fitted_dell_model_drives_a_round_in_spawned_workers(tiny_config, tmp_path):
    """The knowledge spaces' DPMM memo stays behind in ``driving_copy``: handed to spawned
    collector workers it broke every DAgger round of a DeLL run with 2 workers."""
    from dell_rl.lifelong import make_strategy
    from dell_rl.study.protocol import model_for

    cfg = load_config(tiny_config)
    strategy = make_strategy("dell", cfg.strategy_config("dell"))
    model = model_for(cfg, strategy, 0)
    expert = TaskStorage.open(cfg.data_dir / "Merge")
    LifelongTrainer(model, strategy, dataclasses.replace(cfg.train, epochs=1, epochs_aux=0),
                    progress=False).train_task(0, "Merge", expert, [])
    assert model.trajectory_space.dpmm is not None
    copy = model.driving_copy()
    assert copy.trajectory_space.dpmm is None and copy.feature_space.dpmm is None
    assert model.trajectory_space.dpmm is not None and not copy.training  # the original keeps its fit
    td = expert[:4].select(keys.OBS_BEV, keys.OBS_OBJECTS, keys.OBS_EGO, keys.TASK)
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(copy(td.clone())[keys.MODEL_WAYPOINTS], model(td.clone())[keys.MODEL_WAYPOINTS])
    rounds = DaggerRounds(DaggerConfig(enabled=True, rounds=1, frames=60, beta=0.0, workers=2), tmp_path, cfg.data.env)
    rec = rounds.run_round("Merge", 0, strategy.eval_policy(copy), progress=False)
    assert rec["learner_frames"] >= 60
