"""Dynamic knowledge spaces (paper §3.2): DPMM cluster anchors held as growable buffers.

* :class:`FeatureKnowledgeSpace` clusters flattened ``model/fused`` features (``11·D`` dims);
  its anchors feed the FFEM.
* :class:`TrajectoryKnowledgeSpace` clusters expert waypoints (``20`` dims); its anchors feed
  the TFEM and the evolutionary trajectory decoder.

Anchors live in a preallocated table of ``K_max`` rows (``ids``, ``means``, ``variances``,
``weights`` and an ``active`` mask), all *buffers*: the number of anchors can change without
touching any parameter, the optimizer, or a :class:`~torchrl.objectives.LossModule` built
earlier (buffers are updated in place), and every tensor keeps its shape so checkpoints load
whatever the anchor count. A checkpoint written with another ``K_max`` loads too, as long as
its active anchors fit the table.

Row assignment is stable: an anchor keeps its row while its DPMM id lives, so a row can be
tracked across refits; new ids take free rows.

Each space owns a :class:`dell_rl.dpmm.DPMM` (created on the first :meth:`refit`); its
state is saved with the module (``state_dict()["..._extra_state"]``).

Example:
    >>> import torch
    >>> from dell_rl.modules import TrajectoryKnowledgeSpace
    >>> space = TrajectoryKnowledgeSpace(max_anchors=8)
    >>> space.num_active
    0
    >>> space.set_anchors(torch.zeros(3, 10, 2), ids=torch.tensor([4, 7, 9]))
    >>> space.num_active, space.active_ids().tolist()
    (3, [4, 7, 9])
    >>> means, mask = space.table()
    >>> means.shape, mask.shape
    (torch.Size([8, 20]), torch.Size([8]))
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from dell_rl.data import keys

try:  # the DPMM is a sibling package; keep this module importable while it is missing
    from dell_rl.dpmm import DPMM

    _has_dpmm = True
    _DPMM_ERR: Exception | None = None
except ImportError as err:  # pragma: no cover - exercised only without dell_rl.dpmm.DPMM
    DPMM = None
    _has_dpmm = False
    _DPMM_ERR = err

__all__ = ["FeatureKnowledgeSpace", "KnowledgeSpace", "TrajectoryKnowledgeSpace"]

logger = logging.getLogger(__name__)

_TABLE = ("ids", "means", "variances", "weights", "active")


class KnowledgeSpace(nn.Module):
    """A DPMM-backed anchor table of ``max_anchors`` rows of dimension ``dim``.

    Args:
        dim: dimension of one anchor (``11·D`` features or ``20`` waypoint coordinates).
        max_anchors: rows of the table (``K_max``); the DPMM is capped at this many components.
        gamma0: DP concentration of the DPMM.
        n_laps: default memoVB laps of :meth:`refit`.
        seed: seed of the DPMM.
        dpmm_kwargs: more keyword arguments of :class:`dell_rl.dpmm.DPMM` (e.g.
            ``projection_dim``, ``prior_variance``).
        restart_first_task: while no task has ended, every :meth:`refit` restarts the DPMM
            (:meth:`dell_rl.dpmm.DPMM.restart`), so its feature map, scaling and prior come
            from that refit's data instead of the first refit's.
    """

    def __init__(
        self, dim: int, max_anchors: int, *, gamma0: float = 5.0, n_laps: int = 10, seed: int = 0,
        dpmm_kwargs: Mapping[str, Any] | None = None, restart_first_task: bool = False,
    ) -> None:
        super().__init__()
        if dim < 1 or max_anchors < 1:
            raise ValueError(f"dim and max_anchors must be >= 1, got {dim} and {max_anchors}")
        self.dim = int(dim)
        self.max_anchors = int(max_anchors)
        self.gamma0 = float(gamma0)
        self.n_laps = int(n_laps)
        self.seed = int(seed)
        self.dpmm_kwargs = dict(dpmm_kwargs or {})
        self.restart_first_task = bool(restart_first_task)
        self.register_buffer("ids", torch.full((max_anchors,), -1, dtype=torch.int64))
        self.register_buffer("means", torch.zeros(max_anchors, dim))
        self.register_buffer("variances", torch.ones(max_anchors, dim))
        self.register_buffer("weights", torch.zeros(max_anchors))
        self.register_buffer("active", torch.zeros(max_anchors, dtype=torch.bool))
        self.dpmm: Any = None

    # --- reading ---------------------------------------------------------------------------
    @property
    def num_active(self) -> int:
        """How many anchors are active (``K`` of the paper)."""
        return int(self.active.sum())

    def table(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(means [K_max, dim], active [K_max])``: the whole table, for masked modules."""
        return self.means, self.active

    def active_ids(self) -> torch.Tensor:
        """DPMM ids of the active anchors, in row order."""
        return self.ids[self.active]

    def anchors(self) -> dict[str, torch.Tensor]:
        """The active anchors: ``ids``, ``means``, ``variances``, ``weights`` (row order)."""
        a = self.active
        return {
            "ids": self.ids[a], "means": self.means[a], "variances": self.variances[a],
            "weights": self.weights[a],
        }

    @torch.no_grad()
    def assign(self, x: torch.Tensor) -> torch.Tensor:
        """DPMM id ``int64 [N]`` of the component each point of ``x`` (the :meth:`refit` shapes)
        belongs to (the most responsible one; it may lie beyond the table's ``K_max`` rows)."""
        if self.dpmm is None:
            raise RuntimeError(f"{type(self).__name__} has no DPMM yet: call refit(x) first")
        return self.dpmm.predict(self._flatten(x, "assign input").detach()).cpu()

    def _flatten(self, x: torch.Tensor, what: str) -> torch.Tensor:
        x = torch.as_tensor(x)
        if x.ndim >= 1 and x.shape[-1] == self.dim:
            return x.reshape(-1, self.dim)
        if x.ndim >= 2 and x.shape[-2:].numel() == self.dim:
            return x.reshape(-1, self.dim)
        raise ValueError(
            f"{type(self).__name__}: {what} of shape {tuple(x.shape)} does not flatten to "
            f"[N, {self.dim}]"
        )

    # --- writing ---------------------------------------------------------------------------
    @torch.no_grad()
    def set_anchors(
        self,
        means: torch.Tensor,
        variances: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
        ids: torch.Tensor | None = None,
    ) -> None:
        """Replace the active anchors (in place: no shape or parameter changes).

        Args:
            means: ``[K, dim]`` (or ``[K, *shape]`` flattening to ``dim``), ``K <= max_anchors``.
            variances: ``[K, dim]`` diagonal variances (default ones).
            weights: ``[K]`` mixture weights (default uniform).
            ids: ``[K]`` int64 stable ids (default ``0..K-1``); rows of ids already in the table
                are kept, new ids take free rows, missing ids are deactivated.
        """
        means = torch.as_tensor(means)
        k = means.shape[0] if means.ndim else 0
        means = self._flatten(means, "means") if k else means.reshape(0, self.dim)
        if k > self.max_anchors:
            raise ValueError(
                f"{type(self).__name__}: {k} anchors exceed the table of {self.max_anchors} rows; "
                "raise the model config's *_anchors_max (or cap the DPMM's max_components)"
            )
        dev, dt = self.means.device, self.means.dtype
        means = means.to(dev, dt)
        variances = (
            torch.ones_like(means) if variances is None
            else self._flatten(torch.as_tensor(variances), "variances").to(dev, dt)
        )
        weights = (
            torch.full((k,), 1.0 / max(k, 1), device=dev, dtype=dt) if weights is None
            else torch.as_tensor(weights).reshape(-1).to(dev, dt)
        )
        ids = (
            torch.arange(k, device=dev) if ids is None
            else torch.as_tensor(ids).reshape(-1).to(dev, torch.int64)
        )
        if variances.shape != means.shape or weights.shape != (k,) or ids.shape != (k,):
            raise ValueError(
                f"{type(self).__name__}.set_anchors: got means {tuple(means.shape)}, variances "
                f"{tuple(variances.shape)}, weights {tuple(weights.shape)}, ids {tuple(ids.shape)}; "
                "they must agree on K"
            )
        if ids.unique().numel() != k or (ids < 0).any():
            raise ValueError(f"anchor ids must be unique and >= 0, got {ids.tolist()}")
        if not torch.isfinite(means).all() or not torch.isfinite(variances).all():
            raise ValueError(f"{type(self).__name__}.set_anchors: non-finite means or variances")
        # stable rows: old ids keep their row, new ids take the lowest free rows
        old = {int(i): r for r, i in enumerate(self.ids.tolist()) if self.active[r]}
        rows = [-1] * k
        taken = set()
        for j, i in enumerate(ids.tolist()):
            if i in old:
                rows[j] = old[i]
                taken.add(old[i])
        free = iter(r for r in range(self.max_anchors) if r not in taken)
        rows = [r if r >= 0 else next(free) for r in rows]
        rows_t = torch.as_tensor(rows, dtype=torch.int64, device=dev)
        self.active.zero_()
        self.ids.fill_(-1)
        self.weights.zero_()
        self.means.zero_()
        self.variances.fill_(1.0)
        if k:
            self.active[rows_t] = True
            self.ids[rows_t] = ids
            self.means[rows_t] = means
            self.variances[rows_t] = variances
            self.weights[rows_t] = weights

    # --- DPMM -------------------------------------------------------------------------------
    def _make_dpmm(self, device: torch.device) -> Any:
        if not _has_dpmm:
            raise ImportError(
                f"{type(self).__name__}.refit needs dell_rl.dpmm.DPMM, which failed to import "
                f"({_DPMM_ERR}); set anchors with set_anchors(...) instead"
            )
        return DPMM(
            self.dim, gamma0=self.gamma0, max_components=self.max_anchors, device=device,
            seed=self.seed, **self.dpmm_kwargs,
        )

    @torch.no_grad()
    def refit(self, x: torch.Tensor, n_laps: int | None = None) -> int:
        """Fit the DPMM to ``x`` (``[N, dim]`` or shapes flattening to it) and load its anchors.

        The first call creates the DPMM; later calls continue it (the current task's data
        replace the task's memo; finished tasks stay, see :meth:`end_task`), or, with
        ``restart_first_task`` and no task ended yet, restart it.
        Returns the number of active anchors.
        """
        x = self._flatten(x, "refit data").detach()
        if x.shape[0] < 2:
            raise ValueError(f"{type(self).__name__}.refit needs at least 2 points, got {x.shape[0]}")
        if self.dpmm is None:
            self.dpmm = self._make_dpmm(x.device)
        elif self.restart_first_task and self.dpmm.task_index == 0:
            self.dpmm.restart()
        self.dpmm.fit(x, n_laps=self.n_laps if n_laps is None else int(n_laps))
        return self.load_components()

    @torch.no_grad()
    def partial_fit(self, batch: torch.Tensor) -> int:
        """One memoVB step on ``batch`` (the DPMM's ``partial_fit``), then reload the anchors."""
        batch = self._flatten(batch, "partial_fit batch").detach()
        if self.dpmm is None:
            self.dpmm = self._make_dpmm(batch.device)
        self.dpmm.partial_fit(batch)
        return self.load_components()

    @torch.no_grad()
    def load_components(self) -> int:
        """Copy the DPMM's current components into the table; returns the active count."""
        if self.dpmm is None:
            raise RuntimeError(f"{type(self).__name__} has no DPMM yet: call refit(x) first")
        comps = self.dpmm.components()
        if isinstance(comps, Mapping):
            ids, weights, means, variances = (
                comps["ids"], comps["weights"], comps["means"], comps["variances"]
            )
        else:  # dell_rl.dpmm.Components (ids, weights, means, variances, counts)
            ids, weights, means, variances = comps.ids, comps.weights, comps.means, comps.variances
        means = torch.as_tensor(means)
        order = torch.as_tensor(weights).reshape(-1).argsort(descending=True)
        if order.numel() > self.max_anchors:
            warnings.warn(
                f"{type(self).__name__}: the DPMM has {order.numel()} components, the table "
                f"{self.max_anchors} rows; keeping the heaviest",
                stacklevel=2,
            )
            order = order[: self.max_anchors]
        order = order.to(means.device)
        self.set_anchors(
            means[order], torch.as_tensor(variances)[order],
            torch.as_tensor(weights).reshape(-1).to(means.device)[order],
            torch.as_tensor(ids).reshape(-1).to(means.device)[order],
        )
        logger.info("%s: %d anchors", type(self).__name__, self.num_active)
        return self.num_active

    def end_task(self) -> None:
        """Freeze the current task's DPMM summaries (old clusters persist without old data)."""
        if self.dpmm is not None:
            self.dpmm.end_task()

    # --- serialisation ------------------------------------------------------------------------
    def get_extra_state(self) -> dict[str, Any]:
        return {"dpmm": None if self.dpmm is None else self.dpmm.state_dict()}

    def set_extra_state(self, state: Any) -> None:
        dpmm_state = (state or {}).get("dpmm")
        if dpmm_state is None:
            self.dpmm = None
            return
        self.dpmm = self._make_dpmm(self.means.device)
        self.dpmm.load_state_dict(dpmm_state)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing, unexpected,
                              errors):
        # a checkpoint with another table size: move its active rows into this table
        k_ckpt = state_dict.get(prefix + "active")
        if k_ckpt is not None and k_ckpt.shape[0] != self.max_anchors:
            active = k_ckpt.to(torch.bool)
            n = int(active.sum())
            if n > self.max_anchors:
                errors.append(
                    f"{prefix}: the checkpoint holds {n} active anchors, this table has "
                    f"{self.max_anchors} rows; build the model with *_anchors_max >= {n}"
                )
                return
            for name in _TABLE:
                src = state_dict[prefix + name][active]
                dst = getattr(self, name).detach().clone()
                if name == "ids":
                    dst.fill_(-1)
                elif name == "variances":
                    dst.fill_(1.0)
                else:
                    dst.zero_()
                dst[:n] = src.to(dst.dtype)
                state_dict[prefix + name] = dst
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing,
                                      unexpected, errors)

    def extra_repr(self) -> str:
        restart = ", restart_first_task=True" if self.restart_first_task else ""
        return f"dim={self.dim}, max_anchors={self.max_anchors}, active={self.num_active}{restart}"


class FeatureKnowledgeSpace(KnowledgeSpace):
    """Feature knowledge space (FKS): anchors ``A_feat [K_f, 11·D]`` over flattened fused features.

    :meth:`refit` and :meth:`set_anchors` accept ``[N, 11, D]`` or ``[N, 11·D]``.
    """

    def __init__(self, fused_dim: int, max_anchors: int = 64, **kwargs: Any) -> None:
        super().__init__(fused_dim, max_anchors, **kwargs)

    def refit(self, x: torch.Tensor, n_laps: int | None = None) -> int:
        """Fit the DPMM to fused features ``[N, 11, D]`` (or ``[N, 11·D]``), load its anchors.

        With the config's ``dpmm_feature_projection_dim`` the DPMM clusters a PCA projection
        (fixed by the first data) and returns the means in the full ``11·D`` space.
        """
        return super().refit(x, n_laps)


class TrajectoryKnowledgeSpace(KnowledgeSpace):
    """Trajectory knowledge space (TKS): anchors ``A_traj [K_t, 20]`` over expert waypoints.

    :meth:`refit` and :meth:`set_anchors` accept ``[N, 10, 2]`` (``expert/waypoints``) or ``[N, 20]``.
    """

    def __init__(self, max_anchors: int = 64, **kwargs: Any) -> None:
        super().__init__(keys.NUM_WAYPOINTS * 2, max_anchors, **kwargs)
