"""Causal feature enhancement (paper §3.3, eq. 3–4): FFEM and TFEM.

Both share one mechanism, :class:`FrontDoorEnhancement`:

1. ``s = SelfAttn(F_in)`` (internal dependencies of the input tokens);
2. ``F_enh = Attn(Q = LN(F_in + s), K = V = F_knowledge) + F_in`` (eq. 3: the expectation over
   the mediator, i.e. over the knowledge anchors; the queries are the input tokens refined by
   the self-attention that precedes the cross-attention in the paper);
3. ``w = σ(MLP(F_enh) + MLP(s))`` and ``F_out = w ⊙ F_enh + (1 − w) ⊙ F_in`` (eq. 4).

The anchor attention (:class:`AnchorAttention`) projects keys and values once per anchor table,
not once per sample, masks inactive rows, and always includes a learned "no anchor" key with a
zero value: with no active anchor, ``F_enh = F_in`` and nothing is ``NaN``.

* :class:`FFEM`: ``A_feat [K_f, 11·D]`` → a projection network → ``[K_f, D]`` knowledge tokens,
  attended by all 11 fused tokens.
* :class:`TFEM`: ``A_traj [K_t, 20]`` → ``[K_t, 10, D]`` by a Fourier positional encoding of
  each waypoint plus a learned time embedding (the temporal extension projection); trajectory
  token ``t`` attends over the ``K_t`` anchors' step-``t`` features.

Example:
    >>> import torch
    >>> from dell_rl.modules import FFEM, TFEM
    >>> ffem = FFEM(dim=32, heads=2)
    >>> anchors, mask = torch.randn(8, 11 * 32), torch.tensor([True] * 3 + [False] * 5)
    >>> out, gate, attn = ffem(torch.randn(4, 11, 32), anchors, mask)
    >>> out.shape, gate.shape, attn.shape, bool(attn[..., 3:].eq(0).all())
    (torch.Size([4, 11, 32]), torch.Size([4, 11, 32]), torch.Size([4, 11, 8]), True)
    >>> out, gate, attn = TFEM(dim=32, heads=2)(torch.randn(4, 10, 32), torch.randn(8, 20), mask)
    >>> out.shape, attn.shape
    (torch.Size([4, 10, 32]), torch.Size([4, 10, 8]))
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dell_rl.data import keys
from dell_rl.modules.heads import WAYPOINT_SCALE_M

__all__ = ["FFEM", "TFEM", "AnchorAttention", "FrontDoorEnhancement"]


class AnchorAttention(nn.Module):
    """Multi-head cross-attention of per-sample queries over a shared, masked anchor table.

    ``forward(q [B, N, D], kv [G, K, D], mask [K]) -> (out [B, N, D], attn [B, N, K])`` where
    ``G = 1`` (every query sees the same anchors) or ``G = N`` (query ``n`` sees ``kv[n]``).
    Keys/values are projected once per call, independent of ``B``. ``attn`` is head-averaged;
    ``1 − attn.sum(-1)`` went to the learned "no anchor" key (whose value is zero).
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim={dim} must be a multiple of heads={heads}")
        self.heads, self.head_dim = heads, dim // heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.null_key = nn.Parameter(torch.zeros(heads, self.head_dim))

    def forward(
        self, q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, d = q.shape
        g, k_rows, _ = kv.shape
        h, dh = self.heads, self.head_dim
        qh = self.q(q).view(b, n, h, dh)
        kh = self.k(kv).view(g, k_rows, h, dh).expand(n, k_rows, h, dh)
        vh = self.v(kv).view(g, k_rows, h, dh).expand(n, k_rows, h, dh)
        scale = 1.0 / math.sqrt(dh)
        scores = torch.einsum("bnhd,nkhd->bnhk", qh, kh) * scale
        scores = scores.masked_fill(~mask.view(1, 1, 1, k_rows), float("-inf"))
        null = torch.einsum("bnhd,hd->bnh", qh, self.null_key).unsqueeze(-1) * scale
        attn = torch.cat([null, scores], dim=-1).softmax(-1)[..., 1:]  # [B, N, H, K]
        out = torch.einsum("bnhk,nkhd->bnhd", attn, vh).reshape(b, n, d)
        return self.out(out), attn.mean(2)


def _mlp(dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim))


class FrontDoorEnhancement(nn.Module):
    """Self-attention, anchor cross-attention with residual (eq. 3), sigmoid gate (eq. 4).

    ``forward(x [B, N, D], knowledge [G, K, D], mask [K]) -> (out, gate [B, N, D], attn [B, N, K])``.
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm_in = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.cross = AnchorAttention(dim, heads)
        self.gate_enh = _mlp(dim)
        self.gate_self = _mlp(dim)

    def forward(
        self, x: torch.Tensor, knowledge: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        xn = self.norm_in(x)
        s, _ = self.self_attn(xn, xn, xn, need_weights=False)
        upd, attn = self.cross(self.norm_q(x + s), self.norm_kv(knowledge), mask)
        enh = upd + x
        gate = torch.sigmoid(self.gate_enh(enh) + self.gate_self(s))
        return gate * enh + (1.0 - gate) * x, gate, attn


class FFEM(nn.Module):
    """Fused Feature Enhancement Module.

    ``forward(fused [B, 11, D], anchors [K_f, 11·D], mask [K_f]) -> (fused', gate, attn)``.
    The projection network maps each feature anchor (a flattened ``11 × D`` scene) to one
    ``D``-dim knowledge token.
    """

    def __init__(self, dim: int, heads: int, num_tokens: int = keys.NUM_WAYPOINTS + 1) -> None:
        super().__init__()
        self.fused_dim = num_tokens * dim
        self.project = nn.Sequential(
            nn.LayerNorm(self.fused_dim), nn.Linear(self.fused_dim, dim), nn.GELU(),
            nn.Linear(dim, dim),
        )
        self.enhance = FrontDoorEnhancement(dim, heads)

    def forward(
        self, fused: torch.Tensor, anchors: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if anchors.shape[-1] != self.fused_dim:
            raise ValueError(
                f"feature anchors have dim {anchors.shape[-1]}, FFEM expects 11·D = {self.fused_dim}"
            )
        knowledge = self.project(anchors.to(fused.dtype)).unsqueeze(0)  # [1, K_f, D]
        return self.enhance(fused, knowledge, mask)


class TFEM(nn.Module):
    """Trajectory Feature Enhancement Module.

    ``forward(traj [B, 10, D], anchors [K_t, 20], mask [K_t]) -> (traj', gate, attn)``.
    Anchors become ``[K_t, 10, D]`` spatio-temporal features: a Fourier encoding of each
    (normalised) waypoint, projected to ``D``, plus a learned embedding of its time step. With
    ``identity_init`` the anchor attention's readout starts at zero, so ``traj' = traj`` until
    training moves it (``model.tfem_identity_init``).
    """

    def __init__(self, dim: int, heads: int, num_frequencies: int = 6, identity_init: bool = False) -> None:
        super().__init__()
        self.register_buffer(
            "frequencies", (2.0 ** torch.arange(num_frequencies)) * math.pi, persistent=False
        )
        n_in = 2 + 4 * num_frequencies
        self.point = nn.Sequential(nn.Linear(n_in, dim), nn.GELU(), nn.Linear(dim, dim))
        self.time = nn.Parameter(torch.randn(keys.NUM_WAYPOINTS, dim) * 0.02)
        self.enhance = FrontDoorEnhancement(dim, heads)
        if identity_init:  # F_out = F_in + w * Attn(...): a zero readout makes it F_in
            nn.init.zeros_(self.enhance.cross.out.weight)
            nn.init.zeros_(self.enhance.cross.out.bias)

    def encode_anchors(self, anchors: torch.Tensor) -> torch.Tensor:
        """``[K, 20]`` waypoint anchors → ``[10, K, D]`` (time-major, one table per step)."""
        pts = anchors.reshape(-1, keys.NUM_WAYPOINTS, 2) / (4.0 * WAYPOINT_SCALE_M)
        ang = pts.unsqueeze(-1) * self.frequencies  # [K, 10, 2, F]
        feats = torch.cat([pts, ang.sin().flatten(-2), ang.cos().flatten(-2)], dim=-1)
        return (self.point(feats) + self.time).transpose(0, 1)

    def forward(
        self, traj: torch.Tensor, anchors: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        knowledge = self.encode_anchors(anchors.to(traj.dtype))
        return self.enhance(traj, knowledge, mask)
