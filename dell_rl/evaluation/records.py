"""Per-route evaluation records and their summary (paper §4.1, Bench2Drive scoring).

Every value in percent lies in 0–100. The summary holds:

- ``driving_score``: mean per-route driving score (route completion × infraction penalties);
- ``success_rate``: percent of routes completed without any infraction;
- ``route_completion``: mean route completion;
- ``ability_success_rate`` / ``ability_driving_score`` / ``ability_route_completion``:
  the same per ability (only the abilities that have routes);
- ``multi_ability_success_rate``: the mean of the per-ability success rates present, so every
  ability weighs the same whatever its number of routes (Bench2Drive's multi-ability mean);
- ``num_routes`` and ``infraction_counts`` (name → total over all routes).

Example:
    >>> from dell_rl.evaluation.records import RouteRecord, summarize
    >>> recs = [
    ...     RouteRecord("Merge", 0, 1001, 100.0, 100.0, True, {}, 120, 0.5),
    ...     RouteRecord("Merge", 1, 1002, 80.0, 48.0, False, {"collision": 1}, 90, 0.4),
    ...     RouteRecord("TSign", 0, 2001, 100.0, 100.0, True, {}, 150, 0.6),
    ... ]
    >>> s = summarize(recs)
    >>> s["success_rate"], s["ability_success_rate"], s["multi_ability_success_rate"]
    (66.66666666666667, {'TSign': 100.0, 'Merge': 50.0}, 75.0)
    >>> s["driving_score"], s["infraction_counts"]
    (82.66666666666667, {'collision': 1})
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from dell_rl.data.keys import ABILITIES

__all__ = ["RouteRecord", "summarize", "format_table"]


@dataclass(frozen=True)
class RouteRecord:
    """The outcome of one evaluation route.

    Args:
        ability: the ability (scenario family) of the route.
        index: position of the route among its ability's evaluation routes.
        seed: the reset seed that drew the route.
        route_completion: percent of the route driven (0–100).
        driving_score: route completion × infraction penalties (0–100).
        success: route completed and no infraction.
        infraction_counts: infraction name → count over the route.
        steps: policy steps until the episode ended.
        wall_time: seconds the route took (the one field that is not reproducible).
    """

    ability: str
    index: int
    seed: int
    route_completion: float
    driving_score: float
    success: bool
    infraction_counts: Mapping[str, int] = field(default_factory=dict)
    steps: int = 0
    wall_time: float = 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict (plain Python types)."""
        d = dataclasses.asdict(self)
        d["infraction_counts"] = {str(k): int(v) for k, v in sorted(self.infraction_counts.items())}
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> RouteRecord:
        """Inverse of :meth:`to_dict`."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown RouteRecord fields {sorted(unknown)}; expected {sorted(names)}")
        return cls(**d)

    def without_timing(self) -> RouteRecord:
        """The record with ``wall_time`` zeroed: what must be identical between two runs."""
        return dataclasses.replace(self, wall_time=0.0)


def _mean(values: Sequence[float]) -> float:
    return float(sum(values) / len(values))


def _ordered_abilities(names: Iterable[str]) -> list[str]:
    """Abilities in the lifelong order of :data:`ABILITIES`, unknown names after, sorted."""
    names = set(names)
    known = [a for a in ABILITIES if a in names]
    return known + sorted(names - set(known))


def summarize(records: Sequence[RouteRecord]) -> dict:
    """Summary metrics of ``records`` (see the module docstring); percent values in 0–100."""
    records = list(records)
    if not records:
        raise ValueError("cannot summarize an empty list of route records")
    by_ability: dict[str, list[RouteRecord]] = {}
    for r in records:
        by_ability.setdefault(r.ability, []).append(r)
    order = _ordered_abilities(by_ability)

    def sr(rs: Sequence[RouteRecord]) -> float:
        return 100.0 * sum(bool(r.success) for r in rs) / len(rs)

    ability_sr = {a: sr(by_ability[a]) for a in order}
    infractions: dict[str, int] = {}
    for r in records:
        for name, count in r.infraction_counts.items():
            infractions[name] = infractions.get(name, 0) + int(count)
    return {
        "driving_score": _mean([r.driving_score for r in records]),
        "success_rate": sr(records),
        "route_completion": _mean([r.route_completion for r in records]),
        "multi_ability_success_rate": _mean(list(ability_sr.values())),
        "ability_success_rate": ability_sr,
        "ability_driving_score": {a: _mean([r.driving_score for r in by_ability[a]]) for a in order},
        "ability_route_completion": {
            a: _mean([r.route_completion for r in by_ability[a]]) for a in order
        },
        "ability_num_routes": {a: len(by_ability[a]) for a in order},
        "num_routes": len(records),
        "infraction_counts": dict(sorted(infractions.items())),
    }


def format_table(summary: Mapping) -> str:
    """A plain-text table of a :func:`summarize` result: per ability routes, SR, DS, RC.

    Example:
        >>> from dell_rl.evaluation.records import RouteRecord, summarize, format_table
        >>> print(format_table(summarize([RouteRecord("Merge", 0, 1, 100.0, 100.0, True)])))
        ability     routes   SR %    DS %    RC %
        Merge            1  100.0   100.0   100.0
        all              1  100.0   100.0   100.0
        multi-ability SR: 100.0 %
    """
    rows = [f"{'ability':<10} {'routes':>7} {'SR %':>6} {'DS %':>7} {'RC %':>7}"]
    for a, n in summary["ability_num_routes"].items():
        rows.append(
            f"{a:<10} {n:>7d} {summary['ability_success_rate'][a]:>6.1f} "
            f"{summary['ability_driving_score'][a]:>7.1f} "
            f"{summary['ability_route_completion'][a]:>7.1f}"
        )
    rows.append(
        f"{'all':<10} {summary['num_routes']:>7d} {summary['success_rate']:>6.1f} "
        f"{summary['driving_score']:>7.1f} {summary['route_completion']:>7.1f}"
    )
    rows.append(f"multi-ability SR: {summary['multi_ability_success_rate']:.1f} %")
    if summary.get("infraction_counts"):
        rows.append(
            "infractions: "
            + ", ".join(f"{k} {v}" for k, v in summary["infraction_counts"].items())
        )
    return "\n".join(rows)
