"""Real-time chunking in the IDM's sampler (geact_server/objectives/rtc.py): eq. 5's weights, the
guidance weight, beta = 0 giving the plain chunk bit for bit, the frozen prefix coming back, and the
previous chunk reaching the IDM's action space through the same normalization the IDM's output leaves by.

FROZEN_TOL: on the debug preset with random weights (live heads, noise 1), the first d rows of a
guided chunk come back within 3e-3 .. 5e-3 of the previous chunk's (measured, d = 3..10, beta = 5),
where the plain sampler misses them by ~4 (another noise draw). 2e-2 leaves room for another
machine's float32 sums; the plain miss is checked to be >= 100x more."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geact_proto import ExecutionState

from geact_server.bench import synthetic_observation
from geact_server.normalization import NormStats, arm_joint_mask
from geact_server.objectives.action_flow import sample_actions
from geact_server.objectives.rtc import guidance_rows, guidance_weight, prefix_weights, sample_actions_guided

FROZEN_TOL = 2e-2


def test_prefix_weights_are_eq5():
    h, d, s = 52, 3, 30
    w = prefix_weights(h, d, h - s).numpy()
    assert np.all(w[:d] == 1) and np.all(w[h - s:] == 0)
    for i in range(d, h - s):
        c = (h - s - i) / (h - s - d + 1)
        assert w[i] == pytest.approx(c * math.expm1(c) / math.expm1(1), rel=1e-6)
    assert np.all(np.diff(w[d - 1:h - s + 1]) < 0)  # decays from 1 to 0 over the overlap
    assert np.all(prefix_weights(52, 0, 22).numpy()[:1] < 1)  # d = 0: nothing frozen
    with pytest.raises(ValueError):
        prefix_weights(52, 10, 5)


def test_guidance_weight_is_the_papers_clipped_formula():
    beta = torch.tensor([5.0, 2.0, 0.0])
    # tau = 1 - t; (1 - tau) / (tau r^2) with r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)
    for t in (0.8, 0.6, 0.4, 0.2):
        tau = 1 - t
        r2 = (1 - tau) ** 2 / (tau ** 2 + (1 - tau) ** 2)
        want = (1 - tau) / (tau * r2)
        np.testing.assert_allclose(guidance_weight(t, beta).numpy(), np.minimum(beta.numpy(), want), rtol=1e-6)
    np.testing.assert_array_equal(guidance_weight(1.0, beta).numpy(), beta.numpy())  # pure noise: infinite, clipped


def _idm_inputs(policy, b: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    c = policy.cfg
    cur = torch.randn(b, c.svp.views, 1, c.idm.tokens_per_frame, c.idm.latent_channels, generator=g)
    fut = torch.randn(b, c.svp.views, 6, c.idm.tokens_per_frame, c.idm.latent_channels, generator=g)
    state = torch.randn(b, c.idm.action_dim, generator=g) * 0.1
    noise = torch.randn(b, c.idm.action_tokens, c.idm.action_dim, generator=g)
    ids = torch.zeros(b, dtype=torch.long)
    return policy.idm.visual_context(cur, fut), state, ids, noise


def test_no_guidance_is_the_plain_sampler_bit_for_bit(debug_policy):
    idm = debug_policy.idm
    with torch.no_grad():
        ctx, state, ids, noise = _idm_inputs(debug_policy)
        plain = sample_actions(idm, state, ids, ctx, noise=noise.clone())
        target = torch.randn_like(noise)
        ones = torch.ones_like(noise)
        beta0 = sample_actions_guided(idm, state, ids, ctx, target, ones, torch.zeros(3), noise=noise.clone())
        w0 = sample_actions_guided(idm, state, ids, ctx, target, torch.zeros_like(noise), torch.full((3,), 5.0),
                                   noise=noise.clone())
        guided = sample_actions_guided(idm, state, ids, ctx, target, ones, torch.full((3,), 5.0), noise=noise.clone())
    assert torch.equal(beta0, plain)  # beta = 0: sample_actions' own steps
    # weight 0 in guided steps: the plain velocity through the differentiable forward (eager CPU float32
    # runs the same kernels with autograd on), so a plain row batched with guided ones is unchanged too
    assert torch.equal(w0, plain)
    assert (guided - plain).abs().max() > 0.1


def test_beta_zero_serves_the_plain_chunk_bit_for_bit(debug_policy):
    obs = synthetic_observation()
    prev = debug_policy.act(obs, seed=2)
    plain = debug_policy.act(obs, seed=1)
    ex = ExecutionState(remaining_actions=prev.actions[30:], delay_steps=6, max_guidance=0.0)
    off = debug_policy.act(obs.model_copy(update={"execution": ex}), seed=1)
    assert np.array_equal(off.actions, plain.actions) and np.array_equal(off.sparse_actions, plain.sparse_actions)


@pytest.mark.parametrize("jacobian", ["vjp", "identity"])
@pytest.mark.parametrize("d", [3, 10])
def test_the_frozen_prefix_comes_back(debug_policy, d, jacobian):
    obs = synthetic_observation()
    prev = debug_policy.act(obs, seed=2).actions[30:]  # another draw: a plan the new one would not follow
    plain = debug_policy.act(obs, seed=1).actions
    ex = ExecutionState(remaining_actions=prev, delay_steps=d, jacobian=jacobian)
    guided = debug_policy.act(obs.model_copy(update={"execution": ex}), seed=1).actions
    frozen = np.abs(guided[:d] - prev[:d]).max()
    assert frozen < FROZEN_TOL, frozen
    assert np.abs(plain[:d] - prev[:d]).max() > 100 * frozen
    # past the guided rows (H - s = 22) the chunk is free: no pull toward the (padded) previous chunk
    assert np.abs(guided[22:] - plain[22:]).max() > 0


def test_identity_and_vjp_rows_batch_together_as_each_alone(debug_policy):
    """vjp [B] picks the Jacobian per row: a batch mixing them gives each row its own chunk, and a batch
    without a vjp row skips the backward pass but steps as the identity rows of a mixed one."""
    idm = debug_policy.idm
    with torch.no_grad():
        ctx, state, ids, noise = _idm_inputs(debug_policy)
        target, ones, beta = torch.randn_like(noise), torch.ones_like(noise), torch.full((3,), 5.0)
        run = lambda vjp: sample_actions_guided(idm, state, ids, ctx, target, ones, beta, torch.tensor(vjp),  # noqa: E731
                                                noise=noise.clone())
        all_vjp, all_id, mixed = run([True] * 3), run([False] * 3), run([True, False, True])
        default = sample_actions_guided(idm, state, ids, ctx, target, ones, beta, noise=noise.clone())
    assert torch.equal(default, all_vjp)  # vjp None: every row the paper's
    torch.testing.assert_close(mixed[[0, 2]], all_vjp[[0, 2]], rtol=0, atol=1e-5)
    torch.testing.assert_close(mixed[1], all_id[1], rtol=0, atol=1e-5)
    assert (all_id - all_vjp).abs().max() > 1e-3  # they are different guidance


def test_the_previous_chunk_is_normalized_as_the_idm_denormalizes(debug_policy):
    """Delta-joint stats: Y is the IDM-space chunk that Policy.inverse_dynamics would turn into the
    remaining absolute targets (offsets from the new state on the arm joints, grippers absolute)."""
    g = torch.Generator().manual_seed(3)
    dof = 14
    mask = torch.zeros(32)
    mask[:dof] = 1
    norm = NormStats(torch.zeros(32), torch.ones(32), torch.randn(32, generator=g) * mask,
                     (torch.rand(32, generator=g) + 0.1) * mask + (1 - mask), delta_mask=arm_joint_mask("aloha"))
    state = torch.zeros(1, 32)
    state[0, :dof] = torch.randn(dof, generator=g)
    rem = np.random.default_rng(0).normal(size=(20, dof)).astype(np.float32)
    y, w, beta, vjp = guidance_rows([ExecutionState(remaining_actions=rem, delay_steps=4, max_guidance=3.0)], [norm],
                               state, ["aloha"], debug_policy.idm)
    back = norm.denormalize_actions(y[0], state[0])
    np.testing.assert_allclose(back[:20, :dof].numpy(), rem, atol=1e-5)
    assert torch.all(w[0, :4, :dof] == 1) and torch.all(w[0, 20:] == 0) and torch.all(w[0, :, dof:] == 0)
    assert beta.tolist() == [3.0] and vjp.tolist() == [True]
    y2, w2, b2, _ = guidance_rows([None], [norm], state, ["aloha"], debug_policy.idm)
    assert not w2.any() and b2.tolist() == [0.0]
