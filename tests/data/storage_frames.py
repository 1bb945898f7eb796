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
        "expert": {"target_speed": 30.0 * torch.rand(length, generator=g),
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


#: the meta fields every exact round trip keeps
ROUND_TRIP_FIELDS = ("ability", "frames", "episodes", "episode_ids", "episode_lengths", "seeds", "keys",
                     "config_hash")


def assert_identical(a, b, fields=ROUND_TRIP_FIELDS) -> None:
    """Two task storages hold the same keys, dtypes, shapes and values, and agree on ``fields``."""
    ta, tb = a[:], b[:]
    assert set(ta.keys(True, True)) == set(tb.keys(True, True))
    for key in ta.keys(True, True):
        assert ta.get(key).dtype == tb.get(key).dtype, key
        assert ta.get(key).shape == tb.get(key).shape, key
        assert torch.equal(ta.get(key), tb.get(key)), key
    for field in fields:
        assert a.meta[field] == b.meta[field], field


def contract_episode(ep: int, length: int, task: int = 2) -> TensorDict:
    """One synthetic episode with every key an import requires (:data:`dell_rl.data.npz_io.REQUIRED`)."""
    g = torch.Generator().manual_seed(ep)
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({
        "obs": {"bev": torch.randint(0, 256, (length, 7, 8, 8), generator=g, dtype=torch.uint8),
                "objects": torch.rand(length, 4, 10, generator=g), "ego": torch.rand(length, len(keys.EGO_FEATURES), generator=g)},
        "expert": {"waypoints": torch.rand(length, 10, 2, generator=g),
                   "target_speed": 30.0 * torch.rand(length, generator=g)},
        keys.TASK: torch.full((length,), task), keys.EPISODE: torch.full((length,), ep),
        keys.STEP: torch.arange(length), keys.SOURCE: torch.zeros(length, dtype=torch.int64),
        "next": {"done": done},
    }, [length])


def contract_storage(root, ability: str = "Merge", ids_lengths=((0, 5), (1, 4), (2, 6)), capacity=None):
    """A committed, complete task storage of :func:`contract_episode` episodes at ``root``."""
    from dell_rl.data.storage import TaskStorage

    st = TaskStorage.create(root, ability, capacity=capacity or sum(n for _, n in ids_lengths))
    st.append([contract_episode(e, n, keys.task_id(ability)) for e, n in ids_lengths],
              [(e, 1000 + e, n) for e, n in ids_lengths])
    st.update_meta(complete=True)
    return st
