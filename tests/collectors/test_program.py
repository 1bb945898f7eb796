"""The one override syntax (``--set KEY=VALUE``) of the collectors/ programs and ``dell``."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dell_rl.collectors.program import program_config
from dell_rl.data.overrides import apply_overrides
from dell_rl.study.config import StudyConfig

PROGRAMS = Path(__file__).resolve().parents[2] / "collectors"


def test_overrides_set_nested_keys_as_yaml_and_leave_the_input_alone():
    cfg = {"workers": 2, "abilities": ["Merge"], "env": {"observation": {"bev_size": 64}}}
    out = apply_overrides(cfg, ["workers=1", "abilities=[GiveWay, TSign]", "env.observation.bev_size=16",
                                "env.scenario.ego_speed=[20.0, 22.0]", "workers=3"])  # the last one wins
    assert out == {"workers": 3, "abilities": ["GiveWay", "TSign"],
                   "env": {"observation": {"bev_size": 16}, "scenario": {"ego_speed": [20.0, 22.0]}}}
    assert cfg == {"workers": 2, "abilities": ["Merge"], "env": {"observation": {"bev_size": 64}}}


@pytest.mark.parametrize("text, match", [
    ("wokers=1", r"write KEY=VALUE .* with a key of workers, env"),
    ("workers", "write KEY=VALUE"),
    ("=1", "write KEY=VALUE"),
    ("workers.x=1", "workers is not a section"),
    ("env.a=[1", "the value is not valid YAML"),
])
def test_bad_overrides_name_the_assignment(text, match):
    with pytest.raises(ValueError, match=match) as err:
        apply_overrides({"workers": 2, "env": {}}, [text])
    assert str(err.value).startswith(f"--set {text!r}: ")


def test_study_config_overrides_are_the_same_syntax_with_sections():
    cfg = StudyConfig().override(["train.epochs=5", "train.refit.max_points=800"])
    assert (cfg.train.epochs, cfg.train.refit.max_points) == (5, 800)
    with pytest.raises(ValueError, match=r"--set 'epochs=5': write SECTION.KEY=VALUE .* with a section of model, data"):
        StudyConfig().override(["epochs=5"])


@pytest.mark.parametrize("name", ["expert", "dagger"])
def test_program_config_is_the_yaml_with_the_overrides(name):
    path = PROGRAMS / f"{name}.yaml"
    want = yaml.safe_load(path.read_text())
    assert program_config(name, path, []) == want
    cfg = program_config(name, path, ["--set", "workers=1", "--set", "seed=3"])
    assert cfg == {**want, "workers": 1, "seed": 3}


def test_a_bad_override_is_a_usage_error(capsys):
    path = PROGRAMS / "expert.yaml"
    with pytest.raises(SystemExit) as exc:
        program_config("expert", path, ["--set", "wokers=1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--set 'wokers=1': write KEY=VALUE" in err and "workers" in err and str(path) in err
    with pytest.raises(SystemExit) as exc:  # the former bare KEY=VALUE arguments
        program_config("expert", path, ["workers=1"])
    assert exc.value.code == 2 and "unrecognized arguments: workers=1" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["expert.py", "dagger.py"])
def test_the_programs_refuse_a_bad_override_before_any_work(name, tmp_path):
    """Run from elsewhere: the programs need only dell_rl, no sibling script."""
    done = subprocess.run([sys.executable, str(PROGRAMS / name), "--set", "nope=1"], capture_output=True,
                          text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "--set 'nope=1': write KEY=VALUE" in done.stderr
