"""The README's CLI examples as a newcomer runs them, and ``dell lifelong --resume RUN_DIR``
alone after a SIGKILL.

Every fenced block of README.md that holds a ``dell`` or ``make`` command carries a marker on
the line before it:

- ``<!-- readme-test: run -->``: every command runs as written, in order, in a fresh directory
  that holds the tiny task storages (``data/tiny/``, copied from the session's collection, so
  ``dell collect --config tiny`` finds them complete), through ``dell_rl.cli.main`` (the
  console script's function) in this process;
- ``<!-- readme-test: parse ... -->``: too long to run here (default / cpu configs, 50-route
  evaluations, user data, torchrun on GPUs or a cluster): every ``dell`` command must parse with
  the CLI's own parser and every ``make`` target must exist; a ``torchrun`` line (also after
  ``srun``) counts as the ``dell`` command it starts (``-m dell_rl.cli ARGS`` or ``--no-python
  dell ARGS``) and must parse too.
"""

import contextlib
import io
import json
import os
import re
import shlex
import shutil
import signal
import subprocess

import pytest
from kill_helpers import DELL, kill_when, strip_timings

from dell_rl.cli import build_parser, main
from dell_rl.data.safe_load import load_tensors
from dell_rl.study.config import config_path, load_config

ROOT = config_path("tiny").resolve().parents[1]
README = ROOT / "README.md"
MARK = re.compile(r"<!-- readme-test: (run|parse)\b.*-->")
#: the run the README's runnable block trains (and the kill drill repeats)
RUN = "runs/tiny/dell/seed_1"
DELL_PLOTS = {"sr_matrix_dell.png", "per_stage.png", "knowledge_spaces.png", "fks_tsne_dell.png",
              "anchors_dell.png"}


def cli_blocks(text: str) -> list[tuple[str | None, list[list[str]], int]]:
    """``(marker, commands, line)`` of every fenced block holding a ``dell`` or ``make`` command
    (commands split as a shell would, comments dropped; ``line`` 1-based, the opening fence)."""
    lines, blocks, i = text.splitlines(), [], 0
    while i < len(lines):
        if not lines[i].startswith("```"):
            i += 1
            continue
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
        commands = [argv for argv in (_command(shlex.split(line, comments=True)) for line in lines[i + 1:end])
                    if argv]
        if commands:
            before = next((lines[k].strip() for k in range(i - 1, -1, -1) if lines[k].strip()), "")
            marker = MARK.fullmatch(before)
            blocks.append((marker.group(1) if marker else None, commands, i + 1))
        i = end + 1
    return blocks


def _command(argv: list[str]) -> list[str] | None:
    """A ``dell`` or ``make`` command as written; a torchrun line as ``["torchrun", *dell ARGS]``
    (the dell command it starts on every rank); None for any other line."""
    if argv and argv[0] in ("dell", "make"):
        return argv
    if argv[:1] != ["torchrun"] and argv[:2] != ["srun", "torchrun"]:
        return None
    for i, word in enumerate(argv[:-1]):
        if (word, argv[i - 1]) == ("dell_rl.cli", "-m") or (word == "dell" and "--no-python" in argv[:i]):
            return ["torchrun", *argv[i + 1:]]
    return ["torchrun"]  # a torchrun line that starts no dell command: fails to parse below


def _run(argv: list[str]) -> str:
    """``dell ARGV`` in this process; its stdout (fails with it on a non-zero exit)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(argv)
    assert rc == 0, f"`dell {shlex.join(argv)}` exited {rc}:\n{out.getvalue()[-2000:]}"
    return out.getvalue()


@pytest.fixture(scope="module")
def newcomer(tiny_config, tmp_path_factory):
    """``(home, outputs)``: a directory where the README's runnable blocks ran as written, and
    the stdout of each command (keyed by its text)."""
    home = tmp_path_factory.mktemp("newcomer")
    shutil.copytree(load_config(tiny_config).data_dir, home / "data" / "tiny")
    outputs, cwd = {}, os.getcwd()
    os.chdir(home)
    try:
        for marker, commands, _ in cli_blocks(README.read_text()):
            for argv in commands if marker == "run" else []:
                assert argv[0] == "dell", f"a runnable README block runs dell commands, not {argv}"
                outputs[shlex.join(argv)] = _run(argv[1:])
    finally:
        os.chdir(cwd)
    return home, outputs


def test_every_cli_block_is_marked_and_its_commands_parse():
    blocks = cli_blocks(README.read_text())
    unmarked = [line for marker, _, line in blocks if marker is None]
    assert not unmarked, (f"README.md blocks at lines {unmarked} hold commands but no "
                          "<!-- readme-test: run|parse ... --> marker (this file's docstring)")
    assert any(marker == "run" for marker, _, _ in blocks)
    parser = build_parser()
    targets = set(re.findall(r"^([a-z][\w-]*):", (ROOT / "Makefile").read_text(), re.M))
    for _, commands, line in blocks:
        for argv in commands:
            if argv[0] == "make":
                assert set(argv[1:]) <= targets, f"README.md line {line}: {shlex.join(argv)}: no such target"
                continue
            if argv[0] == "torchrun":
                assert argv[1:2] in (["lifelong"], ["task"]), f"README.md line {line}: torchrun runs lifelong or task"
            try:
                parser.parse_args(argv[1:])
            except SystemExit:
                pytest.fail(f"README.md block at line {line}: `{shlex.join(argv)}` does not parse")


def test_the_runnable_blocks_run_as_written(newcomer):
    home, outputs = newcomer
    run = home / RUN
    assert {p.name for p in (run / "plots").iterdir()} >= DELL_PLOTS
    report = (run / "report.md").read_text()
    assert "# dell-rl lifelong run: dell, seed 1 (tiny config)" in report
    for name in DELL_PLOTS:
        assert f"](plots/{name})" in report
    lifelong = next(out for cmd, out in outputs.items() if cmd.startswith("dell lifelong --config"))
    lines = lifelong.splitlines()
    assert lines[0].split()[:3] == ["strategy", "seeds", "FR"]
    flat = " ".join(lifelong.split())
    assert "FT / BT (higher is better)" in flat
    assert "each SR is over 1 evaluation route(s) per ability (evaluation seed 0) after each of 5 stage(s); seeds: dell 1" in flat
    assert lines[-1].startswith(f"report: {RUN}/report.md (plots in {RUN}/plots/: ")  # the last line
    resumed = next(out for cmd, out in outputs.items() if cmd.startswith("dell lifelong --resume"))
    assert resumed.splitlines()[0] == lines[0] and resumed.splitlines()[1] == lines[1]  # read back


def test_sigkill_then_resume_with_the_run_directory_alone(newcomer):
    """The README's lifelong run again, SIGKILLed during task 2, then ``dell lifelong --resume
    RUN_DIR`` with no other flag: the config (tiny, not the default), the strategy and the seed
    (1, not 0) come from the run directory, and the results are the uninterrupted run's, the
    extra memory included; only timings differ."""
    home, _ = newcomer
    killed = home / "runs" / "killed"
    proc = subprocess.Popen([*DELL, "lifelong", "--config", "tiny", "--strategy", "dell", "--seed", "1",
                             "--out", "runs/killed", "--no-progress"], cwd=home,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def mid_task_2():  # an epoch of task 2 done, more to come
        try:
            tp = load_tensors(killed / "checkpoint.pt").get("task_progress")
        except (OSError, ValueError):  # not there yet, or being replaced this instant
            return None
        return tp if tp and tp["index"] == 1 else None

    kill_when(proc, mid_task_2, what="a checkpoint during task 2")
    assert proc.returncode == -signal.SIGKILL and not (killed / "results.json").exists()
    done = subprocess.run([*DELL, "lifelong", "--resume", "runs/killed"], cwd=home, capture_output=True,
                          text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.splitlines()[-1].startswith("report: runs/killed/report.md (plots in runs/killed/plots/: ")
    got = json.loads((killed / "results.json").read_text())
    want = json.loads((home / RUN / "results.json").read_text())
    assert (got["config_name"], got["strategy"], got["seed"]) == ("tiny", "dell", 1)
    assert got["cost"]["extra_memory_bytes"] == want["cost"]["extra_memory_bytes"] > 0
    assert strip_timings(got) == strip_timings(want)
    assert {p.name for p in (killed / "plots").iterdir()} >= DELL_PLOTS


@pytest.mark.parametrize("flags, named", [
    (["--seed", "0"], ["--seed 0, but", "is a run of seed 1"]),
    (["--strategy", "finetune"], ["--strategy finetune, but", "is a run of strategy dell"]),
    (["--config", "default"], ["--config default gives config 'default'", "written with config 'tiny'",
                               "data.min_frames: 600 vs 150"]),
    (["--set", "train.epochs=3"], ["--set train.epochs=3 gives config 'tiny'", "train.epochs: 3 vs 2"]),
    (["--dagger"], ["--dagger gives", "dagger.enabled: True vs False"]),
])
def test_resume_refuses_flags_that_contradict_the_run(newcomer, flags, named, capsys, monkeypatch):
    home, _ = newcomer
    monkeypatch.chdir(home)
    before = (home / RUN / "results.json").read_bytes()
    assert main(["lifelong", "--resume", RUN, *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dell lifelong: error: ")
    for text in named:
        assert text in err, (text, err)
    assert f"`dell lifelong --resume {RUN}` alone continues the run" in err
    assert (home / RUN / "results.json").read_bytes() == before


def test_resume_accepts_flags_that_agree_and_names_a_directory_without_a_run(newcomer, capsys, monkeypatch,
                                                                            tmp_path):
    home, _ = newcomer
    monkeypatch.chdir(home)
    assert main(["lifelong", "--resume", RUN, "--config", "tiny", "--strategy", "dell", "--seed", "1",
                 "--set", "eval.workers=1", "--no-progress"]) == 0  # workers do not change results
    assert capsys.readouterr().out.splitlines()[-1].startswith(f"report: {RUN}/report.md")
    (tmp_path / "empty").mkdir()
    assert main(["lifelong", "--resume", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "holds no checkpoint.pt" in err and "dell lifelong --config NAME --strategy S --seed N --out" in err
    assert main(["lifelong", "--resume", str(tmp_path / "nowhere")]) == 2
    assert "no run directory" in capsys.readouterr().err
