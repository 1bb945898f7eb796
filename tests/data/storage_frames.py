"""Synthetic episodes in the storage layout, for the task-storage tests."""

import torch
from tensordict import TensorDict

from dell_rl.data import keys


def episode(ep: int, length: int, task: int = 2) -> TensorDict:
    """One synthetic episode of ``length`` frames (values derived from ``ep`` and the step)."""
    step = torch.arange(length)
    g = torch.Generator().manual_seed(ep)
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({
        "obs": {"bev": torch.rand(length, 3, 8, 8, generator=g), "ego": torch.rand(length, 12, generator=g)},
        "expert": {"target_speed": torch.randint(0, 10, (length,), generator=g),
                   "waypoints": torch.rand(length, 10, 2, generator=g)},
        "aux": {"boxes_mask": torch.rand(length, 4, generator=g) > 0.5},
        keys.TASK: torch.full((length,), task), keys.EPISODE: torch.full((length,), ep),
        keys.STEP: step, keys.ACTION: torch.rand(length, 2, generator=g),
        "next": {"done": done, "reward": torch.rand(length, 1, generator=g)},
    }, [length])


def episodes(ids_lengths) -> tuple[TensorDict, list[tuple[int, int, int]]]:
    """Frames of several episodes and their ``(id, seed, length)`` records."""
    tds = [episode(e, n) for e, n in ids_lengths]
    return torch.cat(tds), [(e, 1000 + e, n) for e, n in ids_lengths]
