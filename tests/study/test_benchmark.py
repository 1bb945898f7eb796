"""``dell benchmark`` on the tiny study: killed between runs and inside one, rerun to the end,
every run complete once and the report the same as an uninterrupted benchmark's."""

import shutil

from kill_helpers import dell, dell_killed, strip_timings

from dell_rl.cli import main
from dell_rl.study.benchmark import run_benchmark, run_dirs
from dell_rl.study.results import find_runs, load_results

_TIMES = ("Time", "Train time (s)")


def _without_times(report: str) -> str:
    """``report.md`` with the timing columns of its tables blanked (they differ run to run)."""
    out, blank = [], []
    for line in report.splitlines():
        cells = line.split(" | ")
        if line.startswith("| ") and any(t in cells for t in _TIMES):
            blank = [i for i, c in enumerate(cells) if c in _TIMES]
        elif not line.startswith("|"):
            blank = []
        elif line.startswith("| "):
            cells = ["—" if i in blank else c for i, c in enumerate(cells)]
        out.append(" | ".join(cells))
    return "\n".join(out)


def test_sigkill_between_and_inside_runs_then_rerun(tiny_config, finetune_run, tmp_path):
    ref, out = tmp_path / "reference", tmp_path / "killed"
    shutil.copytree(finetune_run[0], ref / "finetune" / "seed_0")  # its seed 0, uninterrupted
    run_benchmark(tiny_config, "finetune", 2, ref, progress=False)
    args = ["benchmark", "--config", str(tiny_config), "--strategies", "finetune", "--seeds", "2",
            "--out", str(out), "--no-progress"]
    seed_0, seed_1 = run_dirs(out, ["finetune"], [0, 1])

    dell_killed(("dell_rl.study.benchmark:run_lifelong", 2), *args)  # between the two runs
    assert (seed_0 / "results.json").exists() and not seed_1.exists() and not (out / "report.md").exists()
    dell_killed(("dell_rl.study.protocol:save_checkpoint", 3), *args,  # inside the second run
                after=("dell_rl.study.benchmark:run_lifelong", 2))
    assert (seed_1 / "checkpoint.pt").exists() and not (seed_1 / "results.json").exists()

    done = dell(*args)
    assert done.returncode == 0, done.stderr[-3000:]
    assert find_runs(out) == [seed_0 / "results.json", seed_1 / "results.json"]  # each once
    for got, want in zip(run_dirs(out, ["finetune"], [0, 1]), run_dirs(ref, ["finetune"], [0, 1]), strict=True):
        assert strip_timings(load_results(got) | {"run_dir": None}) == strip_timings(
            load_results(want) | {"run_dir": None}), got
    assert _without_times((out / "report.md").read_text()) == _without_times((ref / "report.md").read_text())


def test_benchmark_prints_notes_and_ends_with_where_the_plots_are(tiny_config, finetune_run, tmp_path, capsys):
    """What `make demo` prints (a `dell benchmark`): the table, the notes that say what FR / PFR /
    FT / BT mean, why a cell is — and what stands behind each number, then where the report and
    its plots are. The runs write no report of their own; the benchmark writes one over them."""
    out = tmp_path / "demo"
    shutil.copytree(finetune_run[0], out / "finetune" / "seed_0")
    shutil.rmtree(out / "finetune" / "seed_0" / "plots")  # the run's own report goes: the
    (out / "finetune" / "seed_0" / "report.md").unlink()   # benchmark writes none in its runs
    assert main(["benchmark", "--config", str(tiny_config), "--strategies", "finetune", "--seeds", "1",
                 "--out", str(out), "--no-progress"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:4] == ["strategy", "seeds", "FR", "PFR"] and lines[1].split()[0] == "finetune"
    flat = " ".join(" ".join(lines[2:-1]).split())
    assert flat.startswith("FR / PFR (lower is better)") and "FT / BT (higher is better)" in flat
    assert "each SR is over 1 evaluation route(s) per ability (evaluation seed 0) after each of 5 stage(s); seeds: finetune 1" in flat
    assert lines[-1] == (f"report: {out / 'report.md'} (plots in {out / 'plots'}/: per_stage.png, "
                         "sr_matrix_finetune.png)")
    assert not (out / "finetune" / "seed_0" / "report.md").exists()
