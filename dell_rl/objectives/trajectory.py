"""The anchor trajectory loss of DeLL (paper eq. 7–9).

``L_traj = L_prob + L_best + L_weighted`` with, for candidates ``Ŷ_trajs`` (anchors + offsets)
and the expert trajectory ``Y``:

* ``Y_probs = softmax(−‖Ŷ_trajs − Y‖₂ / τ)`` over the active anchors (a target, no gradient);
* ``L_prob = KL(Y_probs ‖ Ŷ_probs)`` with ``Ŷ_probs = softmax(logits / τ)``;
* ``L_best = SmoothL1(Ŷ_trajs[k*] − Y)``, ``k*`` the candidate closest to ``Y``;
* ``L_weighted = Σ_k Y_probs[k] · SmoothL1(Ŷ_trajs[k] − Y)``.

SmoothL1 is averaged over the 20 coordinates (metres; transition ``beta``, the model config's
``smooth_l1_beta``, 0 = plain L1); everything is averaged over the batch. Inactive anchor
rows (``mask`` false) take no part.

:func:`multi_path_loss` trains a multi-path waypoint head (``model.waypoint_modes > 1``).

Example:
    >>> import torch
    >>> from dell_rl.objectives.trajectory import anchor_trajectory_loss
    >>> target = torch.zeros(2, 10, 2)
    >>> cands = torch.stack([torch.zeros(2, 20), torch.full((2, 20), 5.0)], dim=1)
    >>> logits = torch.tensor([[10.0, 0.0], [10.0, 0.0]])
    >>> mask = torch.ones(2, 2, dtype=torch.bool)
    >>> terms = anchor_trajectory_loss(cands, logits, mask, target, temperature=1.0)
    >>> sorted(terms), float(terms["best"])
    (['best', 'prob', 'weighted'], 0.0)
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from dell_rl.data import keys

__all__ = ["anchor_trajectory_loss", "average_displacement_error", "multi_path_loss"]


def average_displacement_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance (m) between waypoints ``[..., 10, 2]``."""
    return (pred - target).norm(dim=-1).mean()


def anchor_trajectory_loss(
    candidates: torch.Tensor,
    logits: torch.Tensor,
    mask: torch.Tensor,
    target: torch.Tensor,
    temperature: float = 1.0,
    beta: float = 1.0,
    executed: torch.Tensor | None = None,
    target_temperature: str = "fixed",
) -> dict[str, torch.Tensor]:
    """``prob``, ``best`` and ``weighted`` terms of eq. 7–9, and with ``executed`` an
    ``executed`` term: SmoothL1 of the executed plan ``Ŷ_traj`` itself (eq. 9 as written; the
    text's ``L_best`` regresses the candidate nearest the expert, which need not be the one the
    policy executes).

    Args:
        candidates: ``[B, K, 20]`` candidate trajectories (``model/trajectory_candidates``).
        logits: ``[B, K]`` selection logits (``model/anchor_logits``; ``-inf`` where inactive).
        mask: ``[B, K]`` or ``[K]`` bool, active rows.
        target: ``[B, 10, 2]`` or ``[B, 20]`` expert waypoints.
        temperature: ``τ``.
        beta: SmoothL1 transition in metres (0: L1).
        executed: ``[B, 10, 2]`` or ``[B, 20]`` executed plan (``model/waypoints``), or None.
        target_temperature: ``"fixed"``: the target ``Y_probs = softmax(-dist / τ)`` with τ in
            metres (with τ = 1 m over 20 coordinates nearly one-hot, so rarely-closest candidates
            get almost no weight); ``"spread"``: τ times each frame's standard deviation of the
            candidates' distances (issue 21's deviation 3), a target as soft for a frame whose
            candidates all lie near the expert as for one whose candidates lie far.
    """
    if target_temperature not in ("fixed", "spread"):
        raise ValueError(f"target_temperature must be 'fixed' or 'spread', got {target_temperature!r}")
    b, k, _ = candidates.shape
    target = target.reshape(b, 1, keys.NUM_WAYPOINTS * 2).to(candidates.dtype)
    mask = mask.expand(b, k) if mask.ndim == 1 else mask
    if not bool(mask.any(-1).all()):
        raise ValueError("anchor_trajectory_loss: a sample has no active anchor")
    dist = (candidates - target).norm(dim=-1)  # [B, K]
    neg_inf = torch.finfo(candidates.dtype).min
    with torch.no_grad():
        tau = torch.full_like(dist[:, :1], temperature)
        if target_temperature == "spread":
            n = mask.sum(-1, keepdim=True).clamp(min=1)
            mean = torch.where(mask, dist, 0.0).sum(-1, keepdim=True) / n
            var = torch.where(mask, (dist - mean) ** 2, 0.0).sum(-1, keepdim=True) / n
            tau = tau * var.sqrt().clamp(min=1e-3)
        y_log = (-dist / tau).masked_fill(~mask, float("-inf")).log_softmax(-1)
        y_probs = y_log.exp()
    pred_log = (logits / temperature).masked_fill(~mask, float("-inf")).log_softmax(-1)
    kl = torch.where(mask, y_probs * (y_log - pred_log), torch.zeros_like(dist)).sum(-1)
    per_cand = F.smooth_l1_loss(
        candidates, target.expand(b, k, -1), reduction="none", beta=beta
    ).mean(-1)  # [B, K]
    best = per_cand.gather(1, dist.masked_fill(~mask, -neg_inf).argmin(-1, keepdim=True))
    weighted = (y_probs * per_cand.masked_fill(~mask, 0.0)).sum(-1)
    terms = {"prob": kl.mean(), "best": best.mean(), "weighted": weighted.mean()}
    if executed is not None:
        plan = executed.reshape(b, keys.NUM_WAYPOINTS * 2).to(candidates.dtype)
        terms["executed"] = F.smooth_l1_loss(plan, target[:, 0], beta=beta)
    return terms


def multi_path_loss(paths: torch.Tensor, logits: torch.Tensor, target: torch.Tensor,
                    anchors: torch.Tensor) -> dict[str, torch.Tensor]:
    """``best`` and ``select`` terms of a multi-path head with fixed anchors (MultiPath, Chai et
    al. 2019).

    Each frame is assigned the anchor nearest to the expert path (L1 over the 20 coordinates).
    ``best``: L1 (mean over the coordinates) of that anchor's path; ``select``: cross-entropy
    of the logits against its index. The other paths get no waypoint gradient. Batch means.

    Args:
        paths: ``[B, M, 10, 2]`` (``model/waypoint_modes``: anchors plus offsets).
        logits: ``[B, M]`` (``model/waypoint_mode_logits``).
        target: ``[B, 10, 2]`` expert waypoints.
        anchors: ``[M, 10, 2]`` the head's anchors, or ``[B, M, 10, 2]`` per frame (route frame).

    Example:
        >>> import torch
        >>> anchors = torch.stack([torch.zeros(10, 2), torch.full((10, 2), 4.0)])
        >>> paths = anchors.expand(1, -1, -1, -1)
        >>> terms = multi_path_loss(paths, torch.tensor([[0.0, 0.0]]), torch.full((1, 10, 2), 3.0), anchors)
        >>> float(terms["best"]), round(float(terms["select"]), 4)
        (1.0, 0.6931)
    """
    target = target.to(paths.dtype)
    anchors = anchors.to(paths.dtype)
    if anchors.dim() == 3:
        anchors = anchors.unsqueeze(0)
    assigned = (anchors - target.unsqueeze(1)).abs().flatten(2).mean(-1).argmin(-1)
    chosen = paths[torch.arange(paths.shape[0], device=paths.device), assigned]
    return {"best": (chosen - target).abs().mean(), "select": F.cross_entropy(logits, assigned)}
