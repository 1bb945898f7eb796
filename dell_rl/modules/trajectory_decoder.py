"""Evolutionary trajectory decoder (paper §3.4, eq. 5).

Each active trajectory anchor ``A_traj[k]`` (20-d) becomes one planning token through a
*shared* temporal embedding network ``E``: a new anchor adds a token and no parameter. A
planning transformer (self-attention among anchor tokens, cross-attention to the scene's
trajectory features ``F_traj`` ``[10, D]``) scores the tokens in parallel, and two heads read
them out: selection logits ``[K_t]`` and offsets ``[K_t, 20]``. Then

* ``Ŷ_trajs = A_traj + offsets`` (the candidates),
* ``Ŷ_probs = softmax(logits / τ)``,
* ``Ŷ_traj`` = top-k routing: the probability-renormalised mean of the ``k`` most probable
  candidates (``k = 1``: the argmax candidate).

Outputs are laid out over the whole anchor table (``K_max`` rows): inactive rows have logit
``-inf``, probability ``0``, offset and candidate ``0``. Compute runs over active rows only.

Example:
    >>> import torch
    >>> from dell_rl.modules import EvolutionaryTrajectoryDecoder
    >>> dec = EvolutionaryTrajectoryDecoder(dim=32, heads=2, layers=1)
    >>> anchors, mask = torch.randn(8, 20), torch.tensor([True] * 5 + [False] * 3)
    >>> out = dec(torch.randn(4, 10, 32), anchors, mask)
    >>> out["waypoints"].shape, out["logits"].shape, out["offsets"].shape
    (torch.Size([4, 10, 2]), torch.Size([4, 8]), torch.Size([4, 8, 20]))
    >>> bool(out["logits"][:, 5:].isinf().all())
    True
"""

from __future__ import annotations

import torch
from torch import nn

from dell_rl.data import keys
from dell_rl.modules.heads import WAYPOINT_SCALE_M

__all__ = ["OFFSET_SCALE_M", "AnchorEmbedding", "EvolutionaryTrajectoryDecoder", "PlanningLayer"]

#: offsets are ``OFFSET_SCALE_M ×`` the linear readout, in metres. The same scale as the
#: baseline's waypoint head (:data:`~dell_rl.modules.heads.WAYPOINT_SCALE_M`): DPMM trajectory
#: clusters are broad (on the 256 synthetic frames of ``tests/objectives`` the fit gives 2
#: components of per-coordinate std 5.6 and 6.4 m, up to 16 m at the last waypoint), and the
#: offsets must span a cluster, not just refine its mean. With 2 m, the best candidate's ADE
#: after 100 Adam steps there was 3.1 m; with 10 m, 1.6 m.
OFFSET_SCALE_M = WAYPOINT_SCALE_M
_TRAJ = keys.NUM_WAYPOINTS * 2


class AnchorEmbedding(nn.Module):
    """The shared temporal embedding ``E``: ``[K, 20]`` anchors → ``[K, D]`` planning tokens."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(_TRAJ, dim), nn.GELU(), nn.Linear(dim, dim), nn.LayerNorm(dim)
        )

    def forward(self, anchors: torch.Tensor) -> torch.Tensor:
        return self.net(anchors.reshape(-1, _TRAJ) / WAYPOINT_SCALE_M)


class PlanningLayer(nn.Module):
    """Pre-norm transformer layer: anchor self-attention, cross-attention to context, FFN.

    With ``self_attention=False`` the layer has no anchor self-attention (paper eq. 5 scores
    each anchor token on its own; with it, a new anchor changes the logits and offsets of every
    old one).

    ``forward(tokens [B or 1, K, D], context [B, T, D]) -> (tokens [B, K, D], cross_attn [B, K, T]
    or None)``. Tokens of batch 1 (the first layer's: every sample starts from the same anchor
    embeddings) run the self-attention once and are broadcast to the context's batch after it.
    ``need_weights=False`` skips the head-averaged cross-attention weights (and returns None).
    """

    def __init__(self, dim: int, heads: int, ffn_ratio: int = 2, dropout: float = 0.0,
                 self_attention: bool = True) -> None:
        super().__init__()
        self.n2, self.n3 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.n1 = nn.LayerNorm(dim) if self_attention else None
        self.self_attn = (nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
                          if self_attention else None)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_ratio * dim), nn.GELU(), nn.Linear(ffn_ratio * dim, dim)
        )

    def forward(
        self, tokens: torch.Tensor, context: torch.Tensor, need_weights: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.self_attn is not None:
            x = self.n1(tokens)
            tokens = tokens + self.self_attn(x, x, x, need_weights=False)[0]
        tokens = tokens.expand(context.shape[0], -1, -1)
        upd, attn = self.cross_attn(self.n2(tokens), context, context, need_weights=need_weights)
        tokens = tokens + upd
        return tokens + self.ffn(self.n3(tokens)), attn


class EvolutionaryTrajectoryDecoder(nn.Module):
    """Anchor-token planner with logits and offsets heads, temperature softmax, top-k routing.

    Args:
        dim: token width ``D``.
        heads: attention heads of the planning layers.
        layers: planning layers.
        temperature: ``τ`` of the softmax.
        top_k: candidates blended into the executed plan.
        ffn_ratio: feed-forward width multiple.
        anchor_attention: self-attention among the anchor tokens in every planning layer
            (False: eq. 5 as written, each token scored independently of the others).

    ``forward(traj [B, 10, D], anchors [K_max, 20], mask [K_max]) -> dict`` with
    ``waypoints [B, 10, 2]``, ``logits [B, K_max]``, ``probs [B, K_max]``, ``offsets``
    ``[B, K_max, 20]``, ``candidates [B, K_max, 20]``, ``attention [B, K_max, 10]``.
    """

    def __init__(
        self, dim: int, heads: int, layers: int, *, temperature: float = 1.0, top_k: int = 1,
        ffn_ratio: int = 2, dropout: float = 0.0, anchor_attention: bool = True,
    ) -> None:
        super().__init__()
        self.temperature = float(temperature)
        self.top_k = int(top_k)
        self.embed = AnchorEmbedding(dim)
        self.layers = nn.ModuleList(
            PlanningLayer(dim, heads, ffn_ratio, dropout, anchor_attention) for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim)
        self.logit_head = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 1))
        self.offset_head = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, _TRAJ))
        nn.init.zeros_(self.offset_head[-1].weight)
        nn.init.zeros_(self.offset_head[-1].bias)

    def forward(
        self, traj: torch.Tensor, anchors: torch.Tensor, mask: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        if not bool(mask.any()):
            raise RuntimeError(
                "the evolutionary trajectory decoder has no active trajectory anchor: fill the "
                "trajectory knowledge space first, e.g. model.trajectory_space.refit(expert "
                "waypoints) or .set_anchors(...)"
            )
        b, k_max = traj.shape[0], anchors.shape[0]
        rows = mask.nonzero().squeeze(-1)
        act = anchors[rows].reshape(-1, _TRAJ).to(traj.dtype)  # [K, 20]
        tokens = self.embed(act).unsqueeze(0)  # [1, K, D]: the same for every sample
        attn = None
        for i, layer in enumerate(self.layers):
            tokens, attn = layer(tokens, traj, need_weights=i == len(self.layers) - 1)
        tokens = self.norm(tokens.expand(b, -1, -1))
        logits_a = self.logit_head(tokens).squeeze(-1)  # [B, K]
        offsets_a = self.offset_head(tokens) * OFFSET_SCALE_M  # [B, K, 20]
        cand_a = act.unsqueeze(0) + offsets_a
        probs_a = (logits_a / self.temperature).softmax(-1)
        k = min(self.top_k, rows.numel())
        top_p, top_i = probs_a.topk(k, dim=-1)
        picked = cand_a.gather(1, top_i.unsqueeze(-1).expand(-1, -1, _TRAJ))
        plan = (picked * (top_p / top_p.sum(-1, keepdim=True)).unsqueeze(-1)).sum(1)

        def scatter(val: torch.Tensor, fill: float) -> torch.Tensor:
            out = val.new_full((b, k_max, *val.shape[2:]), fill)
            out[:, rows] = val
            return out

        return {
            "waypoints": plan.view(b, keys.NUM_WAYPOINTS, 2),
            "logits": scatter(logits_a, float("-inf")),
            "probs": scatter(probs_a, 0.0),
            "offsets": scatter(offsets_a, 0.0),
            "candidates": scatter(cand_a, 0.0),
            "attention": scatter(attn, 0.0),
        }
