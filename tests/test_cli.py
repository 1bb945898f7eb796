"""The `dell` CLI: parser structure, `dell eval` output and errors."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dell_rl.cli import BUILTIN_POLICIES, build_parser, main
from dell_rl.data.atomic import write_json_atomic
from dell_rl.data.keys import ABILITIES

SUMMARY_KEYS = {"driving_score", "success_rate", "ability_success_rate", "multi_ability_success_rate"}


def test_parser_has_eval():
    args = build_parser().parse_args(["eval", "--routes-per-ability", "3", "--abilities", "Merge"])
    assert (args.command, args.policy, args.routes_per_ability, args.seed, args.workers) == (
        "eval", "expert", 3, 0, 1)


@pytest.mark.parametrize("command", [["task", "--ability", "Merge"], ["lifelong"], ["benchmark"]])
def test_device_is_a_shorthand_for_train_device(command):
    args = build_parser().parse_args([*command, "--set", "train.epochs=1", "--device", "cpu"])
    assert args.set == ["train.epochs=1", "train.device=cpu"]
    with pytest.raises(SystemExit):
        build_parser().parse_args([*command, "--device", "tpu"])


def test_no_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2


@pytest.mark.parametrize("flag", ["--workers", "--routes-per-ability"])
def test_non_positive_counts_rejected(flag, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["eval", flag, "0"])
    assert exc.value.code == 2
    assert "must be >= 1" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--abilities", "Merge,Parking"], "unknown ability 'Parking'; choose one of"),
        (["--policy", "nope"], "unknown policy 'nope'; choose one of expert"),
        (["--seed", "99"], r"seed must be in \[0, 64\)"),
        (["--env-config", "{not json"], "--env-config must be a JSON object"),
        (["--env-config", "[1, 2]"], "must hold a mapping"),
        (["--env-config", "missing.yaml"], "does not exist"),
        pytest.param(["--device", "cuda"], "no CUDA device is visible; use 'cpu'",
                     marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present")),
    ],
)
def test_eval_errors(argv, match, capsys, tmp_path):
    out = tmp_path / "r.json"
    assert main(["eval", "--no-progress", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dell eval: error:")
    assert re.search(match, err)
    assert not out.exists()


def test_eval_writes_json(tmp_path, capsys):
    out = tmp_path / "nested" / "expert.json"
    rc = main(["eval", "--policy", "expert", "--routes-per-ability", "1", "--seed", "0",
               "--workers", "1", "--abilities", "Merge,TSign", "--no-progress", "--out", str(out)])
    assert rc == 0
    stdout = capsys.readouterr().out
    table = stdout.splitlines()[1:]
    assert stdout.startswith("policy expert: 2 abilities x 1 routes")
    assert table[0].split()[:2] == ["ability", "routes"]
    assert {line.split()[0] for line in table[1:3]} == {"Merge", "TSign"}
    assert any(line.startswith("all ") for line in table)

    data = json.loads(out.read_text())
    assert {"summary", "routes", "config", "versions"} <= set(data)
    s = data["summary"]
    assert SUMMARY_KEYS <= set(s)
    assert set(s["ability_success_rate"]) == {"Merge", "TSign"}
    for key in ("driving_score", "success_rate", "multi_ability_success_rate"):
        assert 0.0 <= s[key] <= 100.0
    assert len(data["routes"]) == 2
    assert {"ability", "seed", "route_completion", "driving_score", "success",
            "infraction_counts", "steps", "wall_time"} <= set(data["routes"][0])
    assert data["config"]["routes_per_ability"] == 1 and data["config"]["policy"] == "expert"
    assert data["versions"]["torchrl"] and data["versions"]["highway-env"]
    assert not [p for p in out.parent.iterdir() if p.name != out.name]  # no temp files left


def test_console_entry_with_workers(tmp_path):
    """`python -m dell_rl.cli` (what the `dell` script runs) with spawned workers."""
    out = tmp_path / "w2.json"
    proc = subprocess.run(
        [sys.executable, "-m", "dell_rl.cli", "eval", "--routes-per-ability", "1",
         "--abilities", f"{ABILITIES[0]},{ABILITIES[2]}", "--workers", "2", "--no-progress",
         "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["config"]["workers"] == 2
    assert [r["ability"] for r in data["routes"]] == [ABILITIES[0], ABILITIES[2]]


#: every ``dell`` subcommand; the entry points must register them all
COMMANDS = ("eval", "collect", "data", "lifelong", "benchmark", "task", "dagger-study", "shift-study", "report")
ROOT = Path(__file__).resolve().parents[1]


def _entry_point(kind: str) -> list[str]:
    """``python -m dell_rl.cli``, or the ``dell`` console script ([project.scripts]) installed
    beside the interpreter running the tests."""
    if kind == "module":
        return [sys.executable, "-m", "dell_rl.cli"]
    script = Path(sys.executable).parent / "dell"
    if not script.is_file():
        pytest.skip(f"no dell console script at {script} (dell-rl is not installed in this environment)")
    return [str(script)]


def _run_all(argvs: list[list[str]]) -> list[tuple[int, str, str]]:
    """``(returncode, stdout, stderr)`` of each ``argv``, run side by side in subprocesses that
    import this checkout's dell_rl, help at a fixed width."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
           "COLUMNS": "100"}
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for argv in argvs]
    try:
        outputs = [p.communicate(timeout=600) for p in procs]
        return [(p.returncode, out, err) for p, (out, err) in zip(procs, outputs, strict=True)]
    finally:
        for p in procs:
            p.kill()


@pytest.mark.parametrize("kind", ["module", "script"])
def test_entry_points_register_every_command(kind, monkeypatch):
    """Both entry points list every subcommand, as the in-process parser does, and each
    subcommand's ``--help`` works (the ``__main__`` guard once sat above the study commands,
    so ``python -m dell_rl.cli lifelong`` was an invalid choice)."""
    entry = _entry_point(kind)
    monkeypatch.setenv("COLUMNS", "100")
    in_process = build_parser().format_help()
    listed = {m[1] for m in re.finditer(r"^    (\S+)", in_process, re.MULTILINE)}  # not the wrapped help
    assert listed == set(COMMANDS)
    (code, out, err), *subs = _run_all([[*entry, "--help"], *([*entry, name, "--help"] for name in COMMANDS)])
    assert code == 0, err
    assert out == in_process
    for name, (code, out, err) in zip(COMMANDS, subs, strict=True):
        assert code == 0, f"{name}: {err}"
        assert out.startswith(f"usage: dell {name} "), out[:200]


def test_eval_help_names_the_registered_policies(capsys):
    """`dell eval --help` names the built-in policies without importing the registry (which
    costs every `--help` seconds): the names it gives are the ones the registry holds."""
    from dell_rl.evaluation import available_policies

    assert available_policies() == sorted(BUILTIN_POLICIES)
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    assert f"built in: {', '.join(BUILTIN_POLICIES)};" in " ".join(capsys.readouterr().out.split())


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    path = tmp_path / "r.json"
    write_json_atomic(path, {"a": 1})
    with pytest.raises(ValueError, match="non-finite"):
        write_json_atomic(path, {"a": float("nan")})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
