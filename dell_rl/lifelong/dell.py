"""The DeLL strategy and its ablations: the DeLL model, trained like fine-tuning.

DeLL needs no rehearsal, regulariser or mask: what it keeps from old tasks lives in its two
knowledge spaces, whose DPMMs the trainer refits between epochs and freezes at the end of each
task (:mod:`dell_rl.trainers.refit`). The ablations switch one module off
(``dell-no-ffem``, ``dell-no-tfem``, ``dell-no-etd``: the rows of the paper's ablation table).

Example:
    >>> from dell_rl.lifelong import make_strategy
    >>> s = make_strategy("dell-no-etd")
    >>> s.architecture, s.model_overrides
    ('dell', {'evolutionary_decoder': False})
"""

from __future__ import annotations

from typing import Any, ClassVar

from dell_rl.lifelong.strategy import Strategy

__all__ = ["DeLL", "ABLATIONS"]

#: ablation name -> the ModelConfig switch it turns off
ABLATIONS: dict[str, dict[str, Any]] = {
    "dell-no-ffem": {"ffem": False},
    "dell-no-tfem": {"tfem": False},
    "dell-no-etd": {"evolutionary_decoder": False},
}


class DeLL(Strategy):
    """The DeLL model (knowledge spaces, FFEM, TFEM, evolutionary decoder), plain SGD."""

    name: ClassVar[str] = "dell"
    architecture: ClassVar[str] = "dell"
    model_overrides: ClassVar[dict[str, Any]] = {}
