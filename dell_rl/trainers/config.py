"""The ``train:`` section of a study config: epochs, batch, learning rate, refits, logging.

Example:
    >>> from dell_rl.trainers.config import TrainConfig
    >>> cfg = TrainConfig.from_dict({"epochs": 2, "batch_size": 16})
    >>> cfg.epochs, cfg.lr, cfg.lr_min
    (2, 0.0003, 3e-05)
    >>> TrainConfig.from_dict({"epoch": 2})
    Traceback (most recent call last):
    ...
    ValueError: unknown key(s) in train: epoch; valid keys: ...
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from dell_rl.data.sections import section_from_dict, section_to_dict

__all__ = ["PRECISIONS", "RefitConfig", "TrainConfig"]

#: ``train.precision``: full fp32, or bfloat16 autocast of the forward and losses
PRECISIONS = ("fp32", "bf16")


@dataclass(frozen=True)
class RefitConfig:
    """When and on how much data the knowledge spaces' DPMMs are refit (DeLL models only).

    Attributes:
        max_points: frames per refit (a seeded subsample of the task's frames).
        every_epoch: refit the feature space after every epoch while the backbone trains (the
            paper's alternating updates); with a frozen backbone the features do not change,
            so it is refit once per task.
        n_laps: memoVB laps per refit (``None``: the model config's ``dpmm_n_laps``).
        batch_size: frames per forward pass when computing fused features.
    """

    max_points: int = 4000
    every_epoch: bool = True
    n_laps: int | None = None
    batch_size: int = 64

    def __post_init__(self) -> None:
        if self.max_points < 2 or self.batch_size < 1:
            raise ValueError("train.refit.max_points must be >= 2 and batch_size >= 1")


@dataclass(frozen=True)
class TrainConfig:
    """How every task is trained (paper §4.2: two stages on task 1, one frozen-backbone stage after).

    Attributes:
        batch_size: frames per optimizer step (strategies may add replayed frames).
        epochs_aux: epochs of task 1's first stage (auxiliary losses only).
        epochs: epochs of every other stage (task 1's second stage, tasks 2..N).
        epoch_frames: at most this many frames an epoch (0: every frame): the epoch trains on
            the first ``epoch_frames // batch_size`` batches of its seeded permutation, so the
            cost of an epoch stays fixed while DAgger rounds grow the data. An epoch over fewer
            frames than this is the same as without the cap.
        lr / lr_min: the cosine schedule of every stage (paper: 3e-4 → 3e-5).
        weight_decay: AdamW weight decay.
        grad_clip: gradient-norm clip (0: off).
        threads: torch CPU threads while training (0: leave torch's default).
        device: ``"auto"`` (CUDA when present), ``"cpu"`` or ``"cuda"``: where the model
            trains, refits its knowledge spaces and drives the evaluation routes.
        precision: ``"fp32"``, or ``"bf16"``: the training forward and losses under
            ``torch.autocast`` in bfloat16 (weights, gradients and optimizer state stay fp32;
            no loss scaling is needed with bf16). For GPUs: on the 2-core CPU machine a cpu-config
            step was 0.85x as fast as in fp32.
        log_every: optimizer steps between two logged loss rows.
        logger: ``"csv"`` (torchrl ``CSVLogger``), ``"tensorboard"`` or ``"none"``.
        refit: the DPMM refit schedule (:class:`RefitConfig`).
        fks_samples_per_task: frames per task whose fused features are kept for the report's t-SNE.
        probe_frames: expert frames per ability of the forgetting probes
            (:class:`~dell_rl.study.probes.PlanProbes`; 0: no probes).
        aux_coef: weight of the auxiliary losses (semantic BEV, CenterNet) wherever the backbone
            trains (the paper: 1). 0 trains the plan alone and skips the aux heads' forward (the
            ``cpu`` config's choice, as in the probes it was tuned with); it needs
            ``epochs_aux: 0``.
        brake_weight: extra weight of the braking frames in the speed loss
            (:func:`~dell_rl.objectives.driving.speed_change_weights`; 0: unweighted).
        start_weight: extra weight of the start frames (standing ego, label moves it off) in
            the speed loss (the same function; 0: unweighted).
        frozen_features: in stages with a frozen backbone (tasks 2..N), compute the fused
            features of the task's frames once (:class:`~dell_rl.trainers.FrozenFeatures`)
            instead of perceiving every batch; false perceives every batch (the two differ by
            float rounding: the perception is not batch-invariant to the bit). The table holds
            ``11 · model.dim`` floats a frame in host memory (2.8 KB on the cpu config).
    """

    batch_size: int = 32
    epochs_aux: int = 1
    epochs: int = 2
    epoch_frames: int = 0
    lr: float = 3e-4
    lr_min: float = 3e-5
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    threads: int = 0
    device: str = "auto"
    precision: str = "fp32"
    log_every: int = 20
    logger: str = "csv"
    refit: RefitConfig = RefitConfig()
    fks_samples_per_task: int = 200
    probe_frames: int = 64
    aux_coef: float = 1.0
    brake_weight: float = 0.0
    start_weight: float = 0.0
    frozen_features: bool = True

    def __post_init__(self) -> None:
        for name in ("batch_size", "epochs", "log_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.epoch_frames and self.epoch_frames < self.batch_size:
            raise ValueError(f"train.epoch_frames must be 0 (every frame) or >= train.batch_size "
                             f"({self.batch_size}), got {self.epoch_frames}")
        if min(self.epochs_aux, self.threads, self.fks_samples_per_task, self.probe_frames) < 0:
            raise ValueError("train.epochs_aux, train.threads, train.fks_samples_per_task, train.probe_frames "
                             "must be >= 0")
        if not 0 < self.lr_min <= self.lr:
            raise ValueError(f"train needs 0 < lr_min <= lr, got lr={self.lr}, lr_min={self.lr_min}")
        if self.aux_coef < 0 or (self.aux_coef == 0 and self.epochs_aux):
            raise ValueError(f"train.aux_coef must be >= 0, and > 0 while train.epochs_aux > 0 (an aux-only "
                             f"stage would train nothing); got aux_coef={self.aux_coef}, epochs_aux={self.epochs_aux}")
        for name in ("brake_weight", "start_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if self.logger not in ("csv", "tensorboard", "none"):
            raise ValueError(f"train.logger must be csv, tensorboard or none, got {self.logger!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"train.device must be auto, cpu or cuda, got {self.device!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"train.precision must be {' or '.join(PRECISIONS)}, got {self.precision!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> TrainConfig:
        return section_from_dict(cls, values, "train")

    def to_dict(self) -> dict[str, Any]:
        return section_to_dict(self)
