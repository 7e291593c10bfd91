"""Real-time chunking (RTC; Black, Galliker, Levine 2025, arXiv 2506.07339, Algorithm 1): the IDM's
sampler with the next chunk posed as inpainting of the chunk the robot is still executing.

The robot runs the previous chunk's first d remaining rows while this one is computed (the
inference delay), so they are frozen to it (weight 1), the rest of the overlap is guided toward it
with weights decaying as eq. 5, and the tail is free. The guidance is pseudoinverse guidance
(PiGDM) on the flow's velocity, adapted to our time direction:

  paper  tau: 0 (noise) -> 1 (data), v_p = A - eps,  A_hat = A_tau + (1 - tau) v_p,
         A <- A + (v_p + w g) / n,  g = e . dA_hat/dA_tau,  e = (Y - A_hat)^T diag(W),
         w = min(beta, (1 - tau) / (tau r^2)),  r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)
  ours   t = 1 - tau: 1 (noise) -> 0 (data), v = eps - a = -v_p (eq. 18),  a_hat = a_t - t v,
         a <- a - (v - w g) / n,  w = min(beta, (t^2 + (1 - t)^2) / (t (1 - t)))

The weight is symmetric in t <-> 1 - t and infinite at pure noise (t = 1), where beta clips it.

A row may ask for g = e instead (`jacobian="identity"`: the Jacobian d a_hat / d a_t taken as the
identity, no backward pass). That Jacobian is I - t dv/da_t, near 0 for a flow whose velocity points
at one answer whatever a_t is (an IDM shown the future), so the paper's g vanishes and the guidance
pulls the prefix without pinning it; with the identity the last step alone moves a_hat most of the
way (w / steps) to Y. Measured in docs/serving.md, "Real-time chunking".
Everything happens in the IDM's own action space: the previous chunk's absolute joint targets are
normalized as the IDM's output is de-normalized (NormStats, from the new observation's state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from geact_proto import ExecutionState

from geact_server.models.idm import IDM, IDMCondition
from geact_server.normalization import NormStats, dim_mask


def prefix_weights(horizon: int, delay: int, guided: int) -> torch.Tensor:
    """W of eq. 5 over H = `horizon` rows: 1 for i < d, c_i (e^c_i - 1) / (e - 1) with
    c_i = (H - s - i) / (H - s - d + 1) for d <= i < H - s, 0 from H - s = `guided` on."""
    if not 0 <= delay <= guided <= horizon:
        raise ValueError(f"prefix_weights: expected 0 <= delay <= guided <= horizon, got {delay}, {guided}, {horizon}")
    i = torch.arange(horizon, dtype=torch.float64)
    c = ((guided - i) / (guided - delay + 1)).clamp(0.0, 1.0)  # > 1 on the frozen rows: clamped to weight 1
    w = c * torch.expm1(c) / math.expm1(1.0)
    w[guided:] = 0.0
    return w.float()


def guidance_weight(t: float, max_guidance: torch.Tensor) -> torch.Tensor:
    """min(beta, (1 - tau) / (tau r_tau^2)) at our time t = 1 - tau, per row (beta [B])."""
    ratio = math.inf if t <= 0.0 or t >= 1.0 else (t * t + (1.0 - t) ** 2) / (t * (1.0 - t))
    return max_guidance.clamp(max=ratio)


def guidance_rows(executions: Sequence[ExecutionState | None], norms: Sequence[NormStats], state: torch.Tensor,
                  embodiments: Sequence[str], idm: IDM
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The robots' chunks in flight in the IDM's space: target Y [B, 54, 32] (standardized as the IDM's
    output, from each row's raw start `state` [B, 32]), weights W [B, 54, 32] (eq. 5 on the dense rows,
    0 on the sparse rows and on the padded dims), beta [B] and vjp [B] (bool: the row's guidance goes
    through the flow's Jacobian). A row without one gets W = 0, beta = 0."""
    cfg = idm.cfg
    b = len(executions)
    target = torch.zeros(b, cfg.action_tokens, cfg.action_dim)
    weights = torch.zeros_like(target)
    beta = torch.zeros(b)
    vjp = torch.zeros(b, dtype=torch.bool)
    for k, (ex, norm, emb) in enumerate(zip(executions, norms, embodiments, strict=True)):
        if ex is None:
            continue
        rows = torch.from_numpy(ex.remaining_actions.astype("float32"))  # [n, dof], absolute joint targets
        raw = torch.zeros(cfg.action_tokens, cfg.action_dim)
        raw[: rows.shape[0], : rows.shape[1]] = rows
        # the inverse of Policy.inverse_dynamics' de-normalization: same stats, same origin (the new state)
        target[k] = norm.normalize_actions(raw, state[k])
        w = prefix_weights(cfg.dense, ex.delay_steps, ex.guided_rows)
        weights[k, : cfg.dense] = w[:, None] * dim_mask(emb).float()[None, :]
        beta[k] = float(ex.max_guidance)
        vjp[k] = ex.jacobian == "vjp"
    return target, weights, beta, vjp


def _guided_velocity(idm: IDM, a: torch.Tensor, t: torch.Tensor, tv: float, cond: IDMCondition,
                     target: torch.Tensor, weights: torch.Tensor, vjp: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (v, g): the velocity at a_t and, per row, the vector-Jacobian product of e = W * (Y - a_hat)
    through a_hat = a_t - t v (the paper's A_hat^1) with respect to a_t (vjp) or e itself (not vjp)."""
    if not bool(vjp.any()):  # no row needs the backward pass
        v = idm.velocity(a, t, cond)
        return v, weights * (target - (a - tv * v))
    with torch.enable_grad():
        x = a.detach().requires_grad_(True)
        v = idm.velocity(x, t, cond)
        a_hat = x - tv * v
        err = (weights * (target - a_hat)).detach()
        (g,) = torch.autograd.grad(a_hat, x, grad_outputs=err)
    return v.detach(), torch.where(vjp[:, None, None], g, err)


@torch.no_grad()
def sample_actions_guided(idm: IDM, state: torch.Tensor, embodiment: torch.Tensor, ctx: torch.Tensor,
                          target: torch.Tensor, weights: torch.Tensor, max_guidance: torch.Tensor,
                          vjp: torch.Tensor | None = None, steps: int = 5, noise: torch.Tensor | None = None,
                          generator: torch.Generator | None = None, cache_context: bool = True) -> torch.Tensor:
    """sample_actions (action_flow.py) with RTC guidance toward `target` [B, 54, 32] under
    `weights` [B, 54, 32], clipped per row at `max_guidance` [B], through the flow's Jacobian where
    `vjp` [B] (None: every row) and as e itself elsewhere (guidance_rows makes all four).
    A step whose weight is 0 for every row is sample_actions' own step, so beta = 0 gives its
    chunk bit for bit; a row with weight 0 in a guided step moves by its plain velocity."""
    cfg = idm.cfg
    b = state.shape[0]
    a = noise if noise is not None else torch.randn(b, cfg.action_tokens, cfg.action_dim, device=state.device,
                                                    generator=generator)
    cond = idm.condition(state, embodiment, ctx, cache_kv=cache_context)
    max_guidance = max_guidance.to(device=a.device, dtype=torch.float32)
    vjp = torch.ones(b, dtype=torch.bool) if vjp is None else vjp
    vjp = vjp.to(device=a.device, dtype=torch.bool)
    for i in range(steps):
        tv = 1.0 - i / steps
        t = torch.full((b,), tv, device=state.device)
        w = guidance_weight(tv, max_guidance)
        if not bool((w > 0).any()):
            a = a - idm.velocity(a, t, cond) / steps
            continue
        v, g = _guided_velocity(idm, a, t, tv, cond, target, weights, vjp)
        a = a - (v - w[:, None, None].to(g.dtype) * g) / steps
    return a  # [B, 54, 32]
