"""dell_rl.lifelong: lifelong strategies behind one interface, and the paper's metrics.

Strategies (:func:`make_strategy`): ``finetune`` (the TF++ baseline), ``er`` (reservoir
replay), ``packnet``, ``ewc``, ``lwf``, ``dell`` and its ablations ``dell-no-ffem``,
``dell-no-tfem``, ``dell-no-etd``, and ``joint`` (all data at once, the upper bound).
"""

from dell_rl.lifelong.dell import ABLATIONS, DeLL
from dell_rl.lifelong.er import ExperienceReplay, ExperienceReplayConfig
from dell_rl.lifelong.ewc import EWC, EWCConfig
from dell_rl.lifelong.joint import Joint
from dell_rl.lifelong.lwf import LwF, LwFConfig
from dell_rl.lifelong.metrics import lifelong_metrics, summary
from dell_rl.lifelong.packnet import PackNet, PackNetConfig, PackNetPolicy
from dell_rl.lifelong.strategy import (
    Stage,
    Strategy,
    StrategyConfig,
    TaskContext,
    available_strategies,
    make_strategy,
    parse_strategies,
    register_strategy,
    strategy_config_from_dict,
)

register_strategy("finetune", Strategy)
register_strategy("er", ExperienceReplay)
register_strategy("packnet", PackNet)
register_strategy("ewc", EWC)
register_strategy("lwf", LwF)
register_strategy("dell", DeLL)
for _name, _switches in ABLATIONS.items():
    register_strategy(_name, DeLL, model_overrides=_switches)
register_strategy("joint", Joint)

__all__ = [
    "ABLATIONS",
    "EWC",
    "DeLL",
    "EWCConfig",
    "ExperienceReplay",
    "ExperienceReplayConfig",
    "Joint",
    "LwF",
    "LwFConfig",
    "PackNet",
    "PackNetConfig",
    "PackNetPolicy",
    "Stage",
    "Strategy",
    "StrategyConfig",
    "TaskContext",
    "available_strategies",
    "lifelong_metrics",
    "make_strategy",
    "parse_strategies",
    "register_strategy",
    "strategy_config_from_dict",
    "summary",
]
