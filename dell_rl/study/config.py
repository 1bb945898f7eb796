"""The study config: one YAML file (``configs/<name>.yaml``) with a typed section per concern.

Sections (every one optional, unknown keys rejected with the valid ones listed):

* ``model:`` — :class:`~dell_rl.modules.ModelConfig` (a strategy sets the architecture and
  the ablation switches on top of it);
* ``data:`` — :class:`DataConfig`: where the task storages live and how big they are;
* ``train:`` — :class:`~dell_rl.trainers.TrainConfig`;
* ``eval:`` — :class:`EvalConfig`: the fixed evaluation routes after every task;
* ``dagger:`` — :class:`~dell_rl.trainers.dagger.DaggerConfig`: closed-loop refinement rounds;
* ``strategies:`` — ``<strategy>: {...}``, each strategy's own knobs;
* ``abilities:`` — the task order (default the paper's five).

Example:
    >>> from dell_rl.study.config import StudyConfig
    >>> cfg = StudyConfig.from_dict({"train": {"epochs": 1}, "eval": {"routes_per_ability": 2}}, name="mine")
    >>> cfg.train.epochs, cfg.eval.routes_per_ability, cfg.data_dir.as_posix()
    (1, 2, 'data/mine')
    >>> StudyConfig.from_dict({"trian": {}})
    Traceback (most recent call last):
    ...
    ValueError: unknown section(s) in the config: trian; valid sections: model, data, train, eval, dagger, strategies, abilities
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from dell_rl.cluster import check_backend
from dell_rl.collectors.collect import PAPER_FRAMES
from dell_rl.collectors.perturbation import Perturbation
from dell_rl.data.atomic import non_finite
from dell_rl.data.keys import ABILITIES, ObservationSpec, task_id
from dell_rl.data.overrides import apply_overrides
from dell_rl.data.sections import section_from_dict, section_to_dict
from dell_rl.envs.config import EnvConfig
from dell_rl.lifelong import available_strategies, strategy_config_from_dict
from dell_rl.modules import ModelConfig
from dell_rl.trainers import TrainConfig
from dell_rl.trainers.dagger import DaggerConfig

__all__ = ["DataConfig", "EvalConfig", "StudyConfig", "config_path", "load_config"]

_SECTIONS = ("model", "data", "train", "eval", "dagger", "strategies", "abilities")
_REPO_CONFIGS = Path(__file__).resolve().parents[2] / "configs"


@dataclass(frozen=True)
class DataConfig:
    """Where the task storages are and how many frames each task gets.

    Attributes:
        dir: the dataset directory (default ``data/<config name>``).
        scale: fraction of the paper's task sizes (184K / 146K / 92K / 78K / 11K frames).
        min_frames: the floor of a task's size (GiveWay at a small scale would otherwise be a
            single episode).
        workers: collector processes (Ray actors with ``backend: ray``).
        seed: collection seed (selects the block of training routes).
        env: env config of every ability (its ``observation`` section sizes the model's input).
        perturbation: steering bursts on the expert's executed action while collecting
            (:class:`~dell_rl.collectors.perturbation.Perturbation`): recovery examples for the
            learner; off by default.
        sizes: frames of the named tasks, in place of ``max(min_frames, scale × paper size)``
            (``{GiveWay: 20000}``: the paper's smallest task at the size of its largest).
        backend: ``local`` or ``ray`` (:mod:`dell_rl.cluster`) for ``dell collect --config``;
            the same storages either way.
    """

    dir: str | None = None
    scale: float = 0.01
    min_frames: int = 500
    workers: int = 2
    seed: int = 0
    env: dict = field(default_factory=dict)
    perturbation: Perturbation = field(default_factory=Perturbation)
    sizes: dict = field(default_factory=dict)
    backend: str = "local"

    def __post_init__(self) -> None:
        check_backend(self.backend)
        if not self.scale > 0 or self.min_frames < 2 or self.workers < 1:
            raise ValueError("data.scale must be > 0, data.min_frames >= 2, data.workers >= 1")
        if not 0 <= self.seed < 64:
            raise ValueError(f"data.seed must lie in [0, 64), got {self.seed}")
        unknown = sorted(set(self.sizes) - set(ABILITIES))
        if unknown:
            raise ValueError(f"data.sizes names unknown abilities {unknown}; known: {', '.join(ABILITIES)}")
        small = {a: n for a, n in self.sizes.items() if not isinstance(n, int) or isinstance(n, bool) or n < 2}
        if small:
            raise ValueError(f"data.sizes must map abilities to frame counts >= 2, got {small}")
        for ability in ABILITIES:  # reject env-config typos now, not at the first reset
            EnvConfig.from_dict(ability, dict(self.env))

    def frames(self, ability: str) -> int:
        """Frames of ``ability``'s task: its entry in ``sizes``, else ``max(min_frames, scale × paper size)``.

        Example:
            >>> cfg = DataConfig(scale=0.11, min_frames=5000, sizes={"GiveWay": 20000})
            >>> cfg.frames("EmgBrake"), cfg.frames("Overtake"), cfg.frames("GiveWay")
            (20240, 8580, 20000)
        """
        if ability in self.sizes:
            return int(self.sizes[ability])
        return max(self.min_frames, round(PAPER_FRAMES[ability] * self.scale))

    @property
    def observation(self) -> ObservationSpec:
        return ObservationSpec(**dict(self.env).get("observation", {}))


@dataclass(frozen=True)
class EvalConfig:
    """The closed-loop evaluation after every task (fixed before any training).

    Attributes:
        routes_per_ability: evaluation routes per ability.
        seed: evaluation seed in [0, 64) (selects the route set; never tuned).
        workers: evaluation processes (Ray tasks with ``backend: ray``).
        backend: ``local`` or ``ray`` (:mod:`dell_rl.cluster`); the same records either way.
    """

    routes_per_ability: int = 5
    seed: int = 0
    workers: int = 2
    backend: str = "local"

    def __post_init__(self) -> None:
        check_backend(self.backend)
        if self.routes_per_ability < 1 or self.workers < 1 or not 0 <= self.seed < 64:
            raise ValueError("eval.routes_per_ability and eval.workers must be >= 1, eval.seed in [0, 64)")


@dataclass(frozen=True)
class StudyConfig:
    """A whole lifelong study's settings (module docstring)."""

    name: str = "default"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    strategies: dict[str, dict] = field(default_factory=dict)
    abilities: tuple[str, ...] = tuple(ABILITIES)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None, name: str = "default") -> StudyConfig:
        values = dict(values or {})
        unknown = sorted(str(k) for k in values if k not in _SECTIONS)
        if unknown:
            raise ValueError(
                f"unknown section(s) in the config: {', '.join(unknown)}; valid sections: "
                f"{', '.join(_SECTIONS)}"
            )
        model = ModelConfig.from_dict(values.get("model") or {})
        data = section_from_dict(DataConfig, values.get("data"), "data")
        train = TrainConfig.from_dict(values.get("train"))
        ev = section_from_dict(EvalConfig, values.get("eval"), "eval")
        dagger = DaggerConfig.from_dict(values.get("dagger"))
        strategies = dict(values.get("strategies") or {})
        for sname, section in strategies.items():
            if sname not in available_strategies():
                raise ValueError(
                    f"strategies.{sname}: unknown strategy; choose from {', '.join(available_strategies())}"
                )
            strategy_config_from_dict(sname, section)
        abilities = tuple(values.get("abilities") or ABILITIES)
        for a in abilities:
            task_id(a)
        if len(set(abilities)) != len(abilities) or len(abilities) < 2:
            raise ValueError(f"abilities must list at least two distinct abilities, got {list(abilities)}")
        if list(abilities) != sorted(abilities, key=task_id):
            raise ValueError(f"abilities must follow the lifelong order {', '.join(ABILITIES)}")
        return cls(name, model, data, train, ev, dagger, strategies, abilities)

    def to_dict(self) -> dict[str, Any]:
        """The mapping :meth:`from_dict` rebuilds this config from."""
        return {
            "model": self.model.to_dict(),
            "data": section_to_dict(self.data),
            "train": self.train.to_dict(),
            "eval": section_to_dict(self.eval),
            "dagger": self.dagger.to_dict(),
            "strategies": {k: dict(v or {}) for k, v in self.strategies.items()},
            "abilities": list(self.abilities),
        }

    @property
    def data_dir(self) -> Path:
        return Path(self.data.dir) if self.data.dir else Path("data") / self.name

    def strategy_config(self, strategy: str) -> dict:
        return dict(self.strategies.get(strategy) or {})

    def hash(self) -> str:
        """A hash of everything that changes results (worker counts and logging excluded)."""
        d = self.to_dict()
        for sec in ("data", "eval"):
            d[sec].pop("workers")
            d[sec].pop("backend")
        d["dagger"].pop("workers")
        d["dagger"].pop("backend")
        for k in ("logger", "log_every"):
            d["train"].pop(k)
        text = json.dumps(d, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def replace(self, **sections: Mapping[str, Any]) -> StudyConfig:
        """A copy with some sections' keys overridden: ``cfg.replace(train={"epochs": 1})``."""
        d = self.to_dict()
        for sec, values in sections.items():
            if sec not in _SECTIONS:
                raise ValueError(f"unknown section {sec!r}; valid sections: {', '.join(_SECTIONS)}")
            if isinstance(d[sec], dict) and isinstance(values, Mapping):
                d[sec] = {**d[sec], **values}
            else:
                d[sec] = values
        return StudyConfig.from_dict(d, self.name)

    def override(self, assignments: Sequence[str]) -> StudyConfig:
        """A copy with dotted keys set from ``SECTION.KEY=VALUE`` strings (values parsed as YAML;
        :func:`~dell_rl.data.overrides.apply_overrides`), as ``--set`` gives them.

        Example:
            >>> cfg = StudyConfig().override(["train.epochs=5", "train.refit.max_points=800"])
            >>> cfg.train.epochs, cfg.train.refit.max_points
            (5, 800)
        """
        d = apply_overrides(self.to_dict(), assignments, sections=_SECTIONS)
        try:
            return StudyConfig.from_dict(d, self.name)
        except ValueError as err:
            raise ValueError(f"--set {' '.join(assignments)}: {err}") from None


def config_path(name: str | Path) -> Path:
    """The YAML file of a config name (``configs/<name>.yaml`` here or in the repository) or path."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml"):
        if not p.is_file():
            raise FileNotFoundError(f"config file {p} does not exist")
        return p
    tried = [Path("configs") / f"{name}.yaml", _REPO_CONFIGS / f"{name}.yaml"]
    for candidate in tried:
        if candidate.is_file():
            return candidate
    known = sorted({c.stem for d in (Path("configs"), _REPO_CONFIGS) if d.is_dir() for c in d.glob("*.yaml")})
    raise FileNotFoundError(
        f"no config named {name!r} (looked at {', '.join(str(t) for t in tried)}); "
        f"known configs: {', '.join(known) or 'none'}; or pass a .yaml path"
    )


def load_config(name: str | Path | Mapping[str, Any]) -> StudyConfig:
    """The :class:`StudyConfig` of a config name, YAML path, or mapping."""
    if isinstance(name, Mapping):
        return StudyConfig.from_dict(name)
    path = config_path(name)
    try:
        values = yaml.safe_load(path.read_text())  # safe_load: no !!python tags, no code
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ValueError(f"config file {path} is not valid YAML: {err}") from None
    if values is None:
        raise ValueError(f"config file {path} is empty; give its sections (see configs/tiny.yaml)")
    if not isinstance(values, Mapping):
        raise ValueError(f"config file {path} must hold a mapping of sections")
    try:
        bad = non_finite(values)
        if bad:  # no setting takes .nan / .inf
            raise ValueError(f"{bad.replace('/', '.')} must be a finite number")
        return StudyConfig.from_dict(values, name=path.stem)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
