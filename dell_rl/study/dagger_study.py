"""DAgger against plain imitation at equal expert-labelled frames: ``dell dagger-study``.

For every ability and seed, two single-task runs of one strategy, each learning the ability as
the first task of a stream (the aux stage, then the main stage of the config's ``train:``):

* ``dagger`` — the study's expert frames of the ability (``N``) plus the run's DAgger rounds
  (the config's ``dagger:`` section, enabled): ``D`` frames labelled by the expert at the states
  the β-mixed learner drove to;
* ``plain`` — the same ``N`` expert frames plus the first ``D`` frames of an *extra* expert
  storage, collected on training routes that neither the dataset nor any DAgger round uses.

So both arms train on ``N + D`` expert-labelled frames; they differ in who chose the states.
Each run is evaluated closed loop on the ability's fixed evaluation routes (``eval:``).

Directory ``OUT``::

    extra/<ability>/                     the extra expert storage (collection seed
                                         (data.seed + 16) mod 32: a block of its own)
    <arm>/<ability>/seed_<s>/results.json  one run (eval.json: every route; logs/; dagger/ for
                                         the DAgger arm)
    dagger_study.json                    every run's row and the per-ability comparison
    dagger_study.md                      the comparison table (mean ± 95 % CI over seeds)

Each run is a :func:`~dell_rl.study.single_task.run_single_task` run, so the study resumes: a
run with a ``results.json`` is read back, any other run directory is cleared and redone.

Example:
    >>> from dell_rl.study.dagger_study import extra_seed
    >>> extra_seed(0), extra_seed(20)
    (16, 4)
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dell_rl.collectors import collect_task
from dell_rl.data.atomic import atomic_write, write_json_atomic
from dell_rl.data.provenance import versions
from dell_rl.data.stream import ConcatFrames, FramePrefix
from dell_rl.lifelong import parse_strategies
from dell_rl.study.config import StudyConfig, load_config
from dell_rl.study.protocol import open_tasks
from dell_rl.study.single_task import run_single_task
from dell_rl.study.statistics import MISSING, format_mean_ci, mean_ci

__all__ = ["ARMS", "SUMMARY_FILE", "comparison_rows", "extra_seed", "run_dagger_study"]

logger = logging.getLogger(__name__)

ARMS = ("dagger", "plain")
SUMMARY_FILE = "dagger_study.json"


def extra_seed(data_seed: int) -> int:
    """Collection seed of the extra expert frames: a route block of the expert range (0..31)
    that the dataset's own seed does not use."""
    return (int(data_seed) + 16) % 32


def _run(cfg: StudyConfig, strategy: str, ability: str, seed: int, data, run_dir: Path, *,
         dagger: bool, routes: int, progress: bool) -> dict[str, Any]:
    return run_single_task(cfg, strategy, ability, seed, run_dir, data=data, dagger=dagger,
                           routes=routes, extra={"arm": "dagger" if dagger else "plain"},
                           progress=progress)


def run_dagger_study(config: StudyConfig | str | Path, seeds: Sequence[int] | int, out_dir: str | Path,
                     *, strategy: str = "finetune", abilities: Sequence[str] | None = None,
                     routes: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the DAgger-vs-plain study (module docstring) and write its summary and table.

    Args:
        config: a :class:`StudyConfig`, config name or YAML path; its ``dagger:`` section sets
            the rounds (enabled here whatever it says), its storages are the ``N`` expert frames.
        seeds: seeds, or a count ``n`` meaning ``0..n-1``.
        out_dir: the study directory.
        strategy: the strategy whose model and eval policy both arms use (one task: the model
            is what differs between strategies).
        abilities: which abilities (default the config's).
        routes: evaluation routes per ability (default ``eval.routes_per_ability``).
        progress: progress bars.

    Returns:
        the summary written to ``OUT/dagger_study.json``.
    """
    cfg = config if isinstance(config, StudyConfig) else load_config(config)
    cfg = cfg.replace(dagger={"enabled": True})
    (strategy,) = parse_strategies(strategy)
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    names = list(abilities or cfg.abilities)
    unknown = [a for a in names if a not in cfg.abilities]
    if not seed_list or unknown:
        raise ValueError(f"give at least one seed and abilities of the config {list(cfg.abilities)}; "
                         f"got seeds {seed_list}, unknown abilities {unknown}")
    routes = int(routes or cfg.eval.routes_per_ability)
    out = Path(out_dir)
    storages = open_tasks(cfg, names)
    rows = []
    for ability in names:
        expert = storages[ability]
        dagger_rows = [_run(cfg, strategy, ability, s, expert, out / "dagger" / ability / f"seed_{s}",
                            dagger=True, routes=routes, progress=progress) for s in seed_list]
        needed = max(r["dagger_frames"] for r in dagger_rows)
        extra = collect_task(ability, max(needed, 1), out / "extra", workers=cfg.data.workers,
                             seed=extra_seed(cfg.data.seed), resume=True, env_config=cfg.data.env,
                             perturbation=cfg.data.perturbation, progress=progress)
        plain_rows = [
            _run(cfg, strategy, ability, s, ConcatFrames([expert, FramePrefix(extra, r["dagger_frames"])]),
                 out / "plain" / ability / f"seed_{s}", dagger=False, routes=routes, progress=progress)
            for s, r in zip(seed_list, dagger_rows, strict=True)
        ]
        rows += dagger_rows + plain_rows
    summary = {
        "config_name": cfg.name, "strategy": strategy, "seeds": seed_list, "routes": routes,
        "dagger": cfg.dagger.to_dict(), "versions": versions(),
        "comparison": comparison_rows(rows),
        "runs": [{k: v for k, v in r.items() if k not in ("versions", "config")} for r in rows],
    }
    summary["dagger_at_least_plain"] = sum(c["dagger_at_least_plain"] for c in summary["comparison"])
    write_json_atomic(out / SUMMARY_FILE, summary)
    atomic_write(out / "dagger_study.md", lambda f: f.write((markdown_table(summary) + "\n").encode()))
    return summary


def comparison_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per ability (in the rows' order): each arm's SR / DS over seeds and the frames used.

    Example:
        >>> rows = [{"ability": "Merge", "arm": a, "seed": s, "success_rate": sr, "driving_score": sr,
        ...          "expert_frames": 900, "dagger_frames": d, "frames_seen": 1}
        ...         for a, d, srs in (("dagger", 0, [60.0, 80.0]), ("plain", 800, [60.0, 60.0]))
        ...         for s, sr in enumerate(srs)]
        >>> c = comparison_rows(rows)[0]
        >>> c["dagger"]["success_rate"], c["plain"]["success_rate"], c["dagger_at_least_plain"]
        (70.0, 60.0, True)
    """
    out = []
    for ability in dict.fromkeys(r["ability"] for r in rows):
        entry: dict[str, Any] = {"ability": ability}
        for arm in ARMS:
            mine = [r for r in rows if r["ability"] == ability and r["arm"] == arm]
            sr, ds = [r["success_rate"] for r in mine], [r["driving_score"] for r in mine]
            entry[arm] = {
                "seeds": [r["seed"] for r in mine],
                "success_rate": mean_ci(sr)[0] if mine else None, "success_rate_per_seed": sr,
                "success_rate_text": format_mean_ci(sr, 1) if mine else MISSING,
                "driving_score": mean_ci(ds)[0] if mine else None,
                "driving_score_text": format_mean_ci(ds, 1) if mine else MISSING,
                "expert_labelled_frames": [r["expert_frames"] + r["dagger_frames"] for r in mine],
                "frames_seen": [r["frames_seen"] for r in mine],
            }
        d, p = entry["dagger"]["success_rate"], entry["plain"]["success_rate"]
        entry["dagger_at_least_plain"] = d is not None and p is not None and d >= p
        out.append(entry)
    return out


def markdown_table(summary: dict[str, Any]) -> str:
    """The study's comparison as a Markdown table."""
    lines = [
        f"DAgger vs plain imitation at equal expert-labelled frames — config `{summary['config_name']}`, "
        f"strategy `{summary['strategy']}`, seeds {summary['seeds']}, {summary['routes']} evaluation "
        "routes per ability; mean ± 95 % CI over seeds.",
        "",
        "| ability | expert-labelled frames | SR plain | SR DAgger | DS plain | DS DAgger | DAgger ≥ plain |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in summary["comparison"]:
        frames = sorted(set(c["dagger"]["expert_labelled_frames"]))
        lines.append(
            f"| {c['ability']} | {', '.join(map(str, frames))} | {c['plain']['success_rate_text']} | "
            f"{c['dagger']['success_rate_text']} | {c['plain']['driving_score_text']} | "
            f"{c['dagger']['driving_score_text']} | {'yes' if c['dagger_at_least_plain'] else 'no'} |"
        )
    lines += ["", f"DAgger at least matches plain imitation (mean SR) on {summary['dagger_at_least_plain']} "
              f"of {len(summary['comparison'])} abilities."]
    return "\n".join(lines)
