"""The forgetting probes after the last task, one row per directory of lifelong runs (mean over
the ``results.json`` below it, one per seed), as markdown::

    python tools/probe_table.py docs/results/probes-cpu-e2/dell docs/results/probes-cpu-e2/dell-no-attn

Per row, over every ability learned before the last task (mean over seeds, the seeds' range in
brackets): how far its executed plan moved (m),
how much its target speed changed (m/s), the share of its probe frames that select another
anchor / mode, since its own task (``stages[-1].probes``); the first ability's plan change alone (the
ability exposed longest); for DeLL runs the per-space shares of its frames on components born
in its task / still on its own task's component (``probes.knowledge_spaces``), the TKS anchor
drift, and K_f, K_t after the last task. One directory per variant: the report
(``dell report``) groups runs by strategy and config name, so it cannot tell ``--set``
variants of one strategy apart.
"""

import argparse
from pathlib import Path

import numpy as np

from dell_rl.study.report import md_table
from dell_rl.study.results import find_runs, load_results


def _mean(values) -> float:
    return float(np.mean(list(values)))


def row(root: Path) -> list[str]:
    runs = [load_results(p) for p in find_runs(root)]
    if not runs:
        raise SystemExit(f"no results.json below {root}: give directories of `dell lifelong` runs")
    last = [r["stages"][-1] for r in runs]
    earlier = runs[0]["abilities"][:-1]

    def probe(key: str, abilities=earlier, scale: float = 1.0, digits: int = 2) -> str:
        """Mean over seeds, with the seeds' range when there are several."""
        per_seed = [scale * _mean(s["probes"][a][key] for a in abilities) for s in last]
        text = f"{_mean(per_seed):.{digits}f}"
        return text if len(per_seed) == 1 else f"{text} ({min(per_seed):.{digits}f}–{max(per_seed):.{digits}f})"

    cells = [str(root), str(len(runs)), probe("plan_change_m"), probe("speed_change_ms"),
             probe("choice_changed", scale=100, digits=0), probe("plan_change_m", earlier[:1])]
    if all("knowledge_spaces" in s["probes"] for s in last):
        for space in ("trajectory", "feature"):
            shares = [[s["probes"]["knowledge_spaces"].get(space, {}).get(a) for a in earlier] for s in last]
            flat = [g for seed in shares for g in seed]
            cells.append("—" if None in flat else
                         f"{100 * _mean(g['own_task'] for g in flat):.0f} / {100 * _mean(g['same_component'] for g in flat):.0f}")
        drift = [s["probes"]["trajectory_anchors"] for s in last]
        cells.append(f"{_mean(d['mean_drift_m'] for d in drift):.2f} / {_mean(d['max_drift_m'] for d in drift):.2f}")
        cells.append("; ".join(f"{s['knowledge_spaces']['K_f']}, {s['knowledge_spaces']['K_t']}" for s in last))
    else:
        cells += ["—"] * 4
    return cells


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="+", metavar="RUNS_DIR", type=Path)
    args = parser.parse_args()
    print(md_table(["runs", "seeds", "plan change (m)", "speed change (m/s)", "another anchor / mode (%)",
                    "first ability's plan change (m)", "TKS own task / same component (%)",
                    "FKS own task / same component (%)", "TKS drift mean / max (m)", "K_f, K_t per seed"],
                   [row(root) for root in args.roots]))
