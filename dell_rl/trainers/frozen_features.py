"""A frozen perception's fused features, computed once per stage rather than at every step.

Tasks 2..N of the lifelong protocol train the planning part only: the perception (backbone, aux
heads, scene decoder) is frozen and in eval mode, so a frame's ``model/fused`` is the same at
every epoch of the stage, yet each training step ran the perception again, most of the step's
time (81 % of the baseline's and 51 % of DeLL's on the ``cpu`` config). :class:`FrozenFeatures`
computes them for every frame of the task's data once (and for the frames a DAgger round adds),
the trainer reads each batch from :meth:`FrozenFeatures.frames` (the task's frames with a
``model/fused`` column) and the model plans from them (:meth:`BaselineModel.reading_fused`).

The perception is not batch-invariant to the bit (a frame's features differ in the 6th digit
with the frames beside it), so the table is built in chunks aligned to multiples of ``chunk``
rows of the data: a table rebuilt from scratch, as after a resume, holds the same bits as one
grown round by round, and a resumed run ends with the weights of an uninterrupted one. The
numbers differ from a run that perceives every batch by that rounding only
(``train.frozen_features: false`` turns the table off).

Frames a strategy adds to a batch (experience replay's memory) are perceived on the spot
(:meth:`FrozenFeatures.attach`).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data import keys
    >>> from dell_rl.modules import BaselineModel, ModelConfig
    >>> model = BaselineModel(ModelConfig.from_size("tiny")).eval()
    >>> model.compute_aux = False
    >>> data = TensorDict({keys.OBS_BEV: torch.rand(5, 7, 64, 64),
    ...                    keys.OBS_OBJECTS: torch.zeros(5, 16, 10),
    ...                    keys.OBS_EGO: torch.zeros(5, len(keys.EGO_FEATURES))}, batch_size=[5])
    >>> features = FrozenFeatures(model, chunk=2)
    >>> batch = features.frames(data)[torch.tensor([4, 0])]
    >>> batch[keys.MODEL_FUSED].shape
    torch.Size([2, 11, 32])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from dell_rl.data import keys
from dell_rl.data.stream import FramesWith
from dell_rl.modules import BaselineModel
from dell_rl.trainers.refit import fused_features

__all__ = ["FrozenFeatures"]


class FrozenFeatures:
    """``model/fused`` of every frame of a task's data under ``model``'s frozen perception.

    Args:
        model: the model whose perception is frozen while the table is in use.
        chunk: frames per perception pass; the table's chunks start at its multiples.

    The table follows the data it is asked for: :meth:`frames` of data with more frames than
    the table computes the new rows (and the last, partial chunk again); data that is not the
    table's data grown at its end needs :meth:`clear` first (the trainer clears at every
    stage's start and after rounds that do not append).
    """

    def __init__(self, model: BaselineModel, chunk: int = 256) -> None:
        if chunk < 1:
            raise ValueError(f"FrozenFeatures: chunk must be >= 1, got {chunk}")
        self.model, self.chunk = model, int(chunk)
        self.table = torch.empty(0)
        #: perception passes over stored frames since construction (for the benchmark and tests)
        self.frames_perceived = 0

    def __len__(self) -> int:
        return len(self.table)

    def clear(self) -> None:
        self.table = torch.empty(0)

    def update(self, data) -> None:
        """Compute the rows of ``data`` the table lacks, from the start of its last chunk."""
        n = len(data)
        if n < len(self.table):
            raise ValueError(f"FrozenFeatures: the data has {n} frames, the table {len(self.table)}; "
                             "clear() before changing the data")
        if n == len(self.table):
            return
        start = (len(self.table) // self.chunk) * self.chunk
        new = fused_features(self.model, data, torch.arange(start, n), batch_size=self.chunk)
        self.frames_perceived += n - start
        self.table = new if start == 0 else torch.cat([self.table[:start], new.to(self.table.dtype)])

    def frames(self, data) -> FramesWith:
        """``data`` with its ``model/fused`` rows beside its own keys (computed as needed)."""
        self.update(data)
        return FramesWith(data, {keys.MODEL_FUSED: self.table})

    @staticmethod
    def take(batch: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        """``(batch, fused)``: a batch of :meth:`frames` without its ``model/fused`` (the keys a
        strategy's ``process_batch`` sees, as without the table), and those rows."""
        fused = batch.pop(keys.MODEL_FUSED)
        return batch.filter_empty_(), fused

    @torch.no_grad()
    def attach(self, batch: TensorDictBase, fused: torch.Tensor) -> TensorDictBase:
        """``batch`` with ``model/fused`` set: ``fused`` for its first rows (the sampled frames,
        which a strategy's ``process_batch`` keeps first and in order), perceived for the rows
        it appended after them."""
        n = fused.shape[0]
        if batch.shape[0] < n:
            raise RuntimeError(f"a strategy's process_batch left {batch.shape[0]} of the {n} sampled "
                               "frames: it may append frames, not drop them (train.frozen_features: false "
                               "perceives every batch whole)")
        if batch.shape[0] > n:
            extra = batch[n:].select(*self.model.in_keys)
            fused = torch.cat([fused, self.model.perceive(extra)[1].to(fused.dtype)])
        return batch.set(keys.MODEL_FUSED, fused)
