"""Joint training: every task's frames at once, one stage, one evaluation (the upper bound).

Not a lifelong strategy: it sees all data together, so its SR "matrix" has a single row (the
evaluation after training) and the forgetting and transfer metrics do not apply to it.

Example:
    >>> from dell_rl.lifelong import make_strategy
    >>> make_strategy("joint").joint
    True
"""

from __future__ import annotations

from typing import ClassVar

from dell_rl.lifelong.strategy import Strategy

__all__ = ["Joint"]


class Joint(Strategy):
    """The TF++-style baseline trained on the union of all tasks' frames."""

    name: ClassVar[str] = "joint"
    joint: ClassVar[bool] = True
