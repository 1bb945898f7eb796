"""Route seeds: training and evaluation routes come from disjoint seed ranges by construction.

A route is the episode that ``env.reset(seed=s)`` draws. Training collection uses seeds below
:data:`EVAL_SEED_BASE`; evaluation uses seeds at or above it, so no evaluation route can appear
in a training set whatever the counts.

Example:
    >>> from dell_rl.envs.seeds import eval_seeds, train_seeds, EVAL_SEED_BASE
    >>> min(eval_seeds("Merge", 5, seed=0)) >= EVAL_SEED_BASE > max(train_seeds("Merge", 1000))
    True
"""

from __future__ import annotations

from dell_rl.data.keys import task_id

EVAL_SEED_BASE = 1 << 30
_ABILITY_STRIDE = 1 << 26  # training seeds per ability
_EVAL_SEED_STRIDE = 1 << 20  # evaluation seeds per (ability, evaluation seed)


def train_seeds(ability: str, n: int, start: int = 0) -> list[int]:
    """``n`` training route seeds of ``ability``, from index ``start`` on."""
    if start < 0 or n < 0 or start + n > _ABILITY_STRIDE:
        raise ValueError(f"training route indices must lie in [0, {_ABILITY_STRIDE}); got {start}+{n}")
    base = task_id(ability) * _ABILITY_STRIDE
    return [base + start + i for i in range(n)]


def eval_seeds(ability: str, n: int, seed: int = 0) -> list[int]:
    """``n`` fixed evaluation route seeds of ``ability`` for evaluation seed ``seed``."""
    if not 0 <= seed < 64 or not 0 <= n <= _EVAL_SEED_STRIDE:
        raise ValueError(f"evaluation seed must lie in [0, 64) and n in [0, {_EVAL_SEED_STRIDE}]")
    base = EVAL_SEED_BASE + (task_id(ability) * 64 + seed) * _EVAL_SEED_STRIDE
    return [base + i for i in range(n)]


def is_eval_seed(seed: int) -> bool:
    return seed >= EVAL_SEED_BASE
