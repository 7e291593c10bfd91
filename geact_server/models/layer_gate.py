"""The input-dependent VLM layer gate of eq. 8: fuse the text-span states of every VLM layer.

alpha_l = softmax_l(g(Pool(h_l[T])));  c_vlm = LN(sum_l alpha_l h_l[T]).
The gate is sized from the VLM's config (num_states = num_hidden_layers + 1), never hard-coded.
"""

from __future__ import annotations

import torch
from torch import nn


class LayerGate(nn.Module):
    def __init__(self, num_states: int, vlm_dim: int, out_dim: int, hidden: int = 256):
        super().__init__()
        self.num_states = num_states
        # Per-layer norm before pooling: the last state comes after the VLM's final norm and has
        # very different statistics from the others (docs/design.md section 2).
        self.layer_norm = nn.LayerNorm(vlm_dim, elementwise_affine=False, eps=1e-6)
        self.gate = nn.Sequential(nn.Linear(vlm_dim, hidden), nn.SiLU(), nn.Linear(hidden, 1))
        self.layer_bias = nn.Parameter(torch.zeros(num_states))  # content-independent layer prior
        self.out_norm = nn.LayerNorm(vlm_dim, eps=1e-6)  # the LN of eq. 8
        self.proj = nn.Linear(vlm_dim, out_dim)  # into the DiT width for cross-attention K/V

    def forward(self, states: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """states [B, L+1, S, d], mask bool [B, S] -> context [B, S, D], alpha [B, L+1]."""
        if states.shape[1] != self.num_states:
            raise ValueError(f"LayerGate: expected {self.num_states} VLM states, got {states.shape[1]}")
        h = self.layer_norm(states.to(self.proj.weight.dtype))  # [B, L+1, S, d]
        m = mask[:, None, :, None].to(h.dtype)  # [B, 1, S, 1]
        pooled = (h * m).sum(2) / m.sum(2).clamp_min(1.0)  # masked mean pool: [B, L+1, d]
        alpha = (self.gate(pooled).squeeze(-1) + self.layer_bias).softmax(dim=-1)  # [B, L+1]
        fused = torch.einsum("bl,blsd->bsd", alpha, h)  # [B, S, d]
        return self.proj(self.out_norm(fused)), alpha
