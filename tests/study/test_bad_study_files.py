"""Bad files into the study readers (a run's results.json, a YAML config): truncated, empty,
wrong dtype, wrong shape, NaN / inf -> a clear error naming the file, nothing written."""

import json
import re

import numpy as np
import pytest
import yaml
from crafted_files import npz_bytes

from dell_rl.study.config import config_path, load_config
from dell_rl.study.protocol import run_lifelong
from dell_rl.study.report import write_report

FAULTS = ("truncated", "empty", "wrong dtype", "wrong shape", "nan")
RESULTS = {"strategy": "finetune", "seed": 0, "abilities": ["Merge", "TSign"],
           "sr_matrix": [[80.0, 20.0], [40.0, 60.0]], "metrics": {"FR": 50.0},
           "stages": [{"after_task": a, "index": i, "driving_score": 70.0, "success_rate": 50.0,
                       "multi_ability_success_rate": 50.0} for i, a in enumerate(["Merge", "TSign"])]}


def _bad_results(fault: str) -> tuple[str, str]:
    text = json.dumps(RESULTS)
    return {
        "truncated": (text[: len(text) // 2], "is truncated or not valid JSON"),
        "empty": ("", "is empty"),
        "wrong dtype": (text.replace("[80.0, 20.0]", '["80", "20"]'), "sr_matrix must be a list of rows of numbers"),
        "wrong shape": (text.replace("[80.0, 20.0]", "[80.0]"), "one column per ability"),
        "nan": (text.replace("80.0", "NaN"), "it holds NaN, not a number"),
    }[fault]


@pytest.mark.parametrize("fault", FAULTS)
def test_a_bad_results_file_is_named_and_no_report_is_written(fault, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    text, match = _bad_results(fault)
    (run / "results.json").write_text(text)
    with pytest.raises(ValueError, match=rf"{run / 'results.json'}.*{match}"):
        write_report([run], tmp_path / "report")
    assert not (tmp_path / "report").exists()


def _bad_config(fault: str) -> tuple[str, str]:
    values = yaml.safe_load(config_path("tiny").read_text())
    text = yaml.safe_dump(values)
    edit = {"wrong dtype": ("lr", "fast"), "wrong shape": ("eval", [1, 2]), "nan": ("lr", float("nan"))}
    if fault in edit:
        key, value = edit[fault]
        section = values["train"] if key == "lr" else values
        section[key] = value
        text = yaml.safe_dump(values)
    return {
        "truncated": (text[: text.index("train:") + 20] + " [0.1", "is not valid YAML"),
        "empty": ("", "is empty; give its sections"),
        "wrong dtype": (text, r"train\.lr must be a number, got 'fast' \(str\)"),
        "wrong shape": (text, "eval must be a mapping, got list"),
        "nan": (text, r"train\.lr must be a finite number"),
    }[fault]


@pytest.mark.parametrize("fault", FAULTS)
def test_a_bad_config_is_named_and_nothing_is_written(fault, tmp_path):
    path = tmp_path / "study.yaml"
    text, match = _bad_config(fault)
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"{path}.*{match}"):
        load_config(path)
    with pytest.raises(ValueError, match=str(path)):
        run_lifelong(path, "finetune", 0, tmp_path / "run", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study.yaml"]


def _bad_artifacts(run, fault, marker):
    """fks_samples.npz and trajectory_anchors.npz of a DeLL run, with ``fault``."""
    fks = {"features": np.zeros((8, 4), np.float32), "ability": np.zeros(8, np.int64)}
    anchors = {"stage_0": np.zeros((3, 10, 2))}
    if fault == "wrong dtype":
        fks["features"], anchors["stage_0"] = np.full((8, 4), "x"), np.full((3, 10, 2), "x")
    elif fault == "wrong shape":
        fks["ability"], anchors["stage_0"] = np.zeros(5, np.int64), np.zeros((3, 10, 3))
    elif fault == "nan":
        fks["features"][2, 1] = anchors["stage_0"][0, 0, 0] = np.nan
    for name, arrays in (("fks_samples.npz", fks), ("trajectory_anchors.npz", anchors)):
        if fault == "crafted pickle":
            (run / name).write_bytes(npz_bytes(marker, **arrays))
        else:
            np.savez(run / name, **arrays)
            if fault in ("truncated", "empty"):
                raw = (run / name).read_bytes()
                (run / name).write_bytes(b"" if fault == "empty" else raw[: len(raw) // 2])
    return {"truncated": "is truncated or not an .npz file", "empty": "is empty",
            "wrong dtype": "non-numeric|is not numeric", "wrong shape": "but 5 ability labels|expected",
            "nan": "holds NaN or inf", "crafted pickle": "holds pickled \\(object\\) arrays"}[fault]


@pytest.mark.parametrize("fault", [*FAULTS, "crafted pickle"])
def test_a_bad_report_artifact_skips_its_plot_with_the_reason(fault, tmp_path):
    run, marker = tmp_path / "run", tmp_path / "pwned"
    run.mkdir()
    artifacts = {"fks_samples": "fks_samples.npz", "trajectory_anchors": "trajectory_anchors.npz"}
    (run / "results.json").write_text(json.dumps({**RESULTS, "strategy": "dell", "artifacts": artifacts}))
    match = _bad_artifacts(run, fault, marker)
    text = write_report([run], tmp_path / "report").read_text()
    for name in artifacts.values():
        assert re.search(rf"Skipped for dell: {run / name}:? .*({match})", text), (name, text[-1500:])
    assert not marker.exists()


def test_a_config_cannot_run_code(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text(f"train: !!python/object/apply:os.system ['touch {tmp_path / 'pwned'}']\n")
    with pytest.raises(ValueError, match=rf"config file {path} is not valid YAML.*python/object/apply"):
        load_config(path)
    assert not (tmp_path / "pwned").exists()


def test_data_sizes_set_a_tasks_frames_and_bad_ones_are_named(tmp_path):
    """``data.sizes`` replaces one task's ``max(min_frames, scale × paper size)``; a typo in an
    ability or a frame count that is no count is refused with the config file's name."""
    values = yaml.safe_load(config_path("tiny").read_text())
    values["data"]["sizes"] = {"GiveWay": 321}
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(values))
    cfg = load_config(path)
    assert cfg.data.frames("GiveWay") == 321
    assert cfg.data.frames("Merge") == max(cfg.data.min_frames, round(92_000 * cfg.data.scale))
    assert load_config(cfg.to_dict()).data.sizes == {"GiveWay": 321}
    for sizes, match in (({"Giveway": 321}, r"unknown abilities \['Giveway'\]"), ({"GiveWay": 1.5}, "frame counts >= 2")):
        values["data"]["sizes"] = sizes
        path.write_text(yaml.safe_dump(values))
        with pytest.raises(ValueError, match=rf"{path}.*{match}"):
            load_config(path)
