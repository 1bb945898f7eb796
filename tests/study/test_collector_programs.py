"""The thin programs in collectors/: expert collection and DAgger rounds from YAML configs."""

import json
import subprocess
import sys
from pathlib import Path

from dell_rl.cli import main
from dell_rl.data.storage import TaskStorage
from dell_rl.study.config import load_config

PROGRAMS = Path(__file__).resolve().parents[2] / "collectors"


def _run(program: str, *overrides: str) -> str:
    sets = [arg for text in overrides for arg in ("--set", text)]
    done = subprocess.run([sys.executable, str(PROGRAMS / program), *sets], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_expert_program_collects_the_listed_abilities(tmp_path):
    out = _run("expert.py", f"out={tmp_path}", "abilities=[GiveWay]", "frames=40", "workers=1",
               "env={observation: {bev_size: 16, max_objects: 4}}")
    st = TaskStorage.open(tmp_path / "GiveWay")
    assert len(st) >= 40 and "GiveWay:" in out


def test_dagger_program_appends_rounds_to_a_copy(tiny_config, tmp_path):
    cfg = load_config(tiny_config)
    run = tmp_path / "run"
    assert main(["task", "--config", str(tiny_config), "--ability", "Merge", "--routes", "1",
                 "--out", str(run), "--no-progress"]) == 0
    expert = TaskStorage.open(cfg.data_dir / "Merge")
    before = len(expert)
    out = _run("dagger.py", f"run={run}", "ability=Merge", f"expert={cfg.data_dir}",
               f"out={tmp_path / 'agg'}", "rounds=1", "frames=30")
    agg = TaskStorage.open(tmp_path / "agg" / "Merge")
    frames = agg[:]
    assert len(agg) >= before + 30 and "round 0" in out
    assert int((frames["source"] == 1).sum()) == agg.meta["rounds"][-1]["learner_frames"] > 0
    assert len(TaskStorage.open(cfg.data_dir / "Merge")) == before  # the dataset is not written
    assert json.loads((run / "results.json").read_text())["ability"] == "Merge"
