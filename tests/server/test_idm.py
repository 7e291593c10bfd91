"""IDM flow matching (eq. 18): masking, sparse weighting, sampler, overfitting."""

import torch

from geact_server.models.idm import IDM
from geact_server.models.idm_config import IDMConfig
from geact_server.objectives.action_flow import SPARSE_WEIGHT, action_fm_loss, sample_actions

TINY = IDMConfig(latent_channels=8, width=32, heads=2, blocks=2, freq_dim=16)


def _batch(b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    cur = torch.randn(b, TINY.views, 1, TINY.tokens_per_frame, TINY.latent_channels, generator=g)
    fut = torch.randn(b, TINY.views, TINY.frames - 1, TINY.tokens_per_frame, TINY.latent_channels, generator=g)
    acts = torch.randn(b, TINY.action_tokens, TINY.action_dim, generator=g)
    dmask = torch.zeros(b, TINY.action_dim, dtype=torch.bool)
    dmask[:, :14] = True
    acts[:, :, 14:] = 0
    return cur, fut, acts, dmask, torch.randn(b, TINY.action_dim, generator=g), torch.zeros(b, dtype=torch.long)


def test_output_shape_and_padded_dims_masked():
    torch.manual_seed(0)
    idm = IDM(TINY)
    cur, fut, acts, dmask, state, emb = _batch()
    ctx = idm.visual_context(cur, fut)
    assert ctx.shape == (2, TINY.context_tokens, TINY.latent_channels)
    t, eps = torch.tensor([0.3, 0.7]), torch.randn_like(acts)
    base = action_fm_loss(idm, acts, dmask, state, emb, ctx, t=t, eps=eps)
    eps2 = eps.clone()
    eps2[:, :, 14:] += 100.0  # targets on padded dims change wildly: loss must not
    torch.testing.assert_close(action_fm_loss(idm, acts, dmask, state, emb, ctx, t=t, eps=eps2), base)


def test_sparse_tokens_weighted():
    assert SPARSE_WEIGHT == 0.1
    torch.manual_seed(0)
    idm = IDM(TINY)  # zero-init output: v = 0, so the loss is the weighted mean of (eps - a)^2
    cur, fut, acts, dmask, state, emb = _batch()
    ctx = idm.visual_context(cur, fut)
    eps = torch.zeros_like(acts)
    acts = torch.zeros_like(acts)
    acts[:, TINY.dense:, :14] = 1.0  # error only on sparse tokens
    loss = action_fm_loss(idm, acts, dmask, state, emb, ctx, t=torch.tensor([0.5, 0.5]), eps=eps)
    expected = SPARSE_WEIGHT * 2 / (TINY.dense + SPARSE_WEIGHT * 2)
    torch.testing.assert_close(loss, torch.tensor(expected))


def test_sampler_uses_five_euler_steps_from_one():
    torch.manual_seed(0)
    idm = IDM(TINY)
    seen = []
    orig = idm.velocity
    idm.velocity = lambda a, t, *r: (seen.append(t[0].item()), orig(a, t, *r))[1]
    cur, fut, _, _, state, emb = _batch()
    a = sample_actions(idm, state, emb, idm.visual_context(cur, fut), steps=5)
    assert a.shape == (2, TINY.action_tokens, TINY.action_dim)
    assert [round(x, 6) for x in seen] == [1.0, 0.8, 0.6, 0.4, 0.2]


def test_idm_overfits_a_fixed_batch():
    torch.manual_seed(0)
    idm = IDM(TINY)
    cur, fut, acts, dmask, state, emb = _batch()
    t = torch.tensor([0.4, 0.8])
    eps = torch.randn(acts.shape, generator=torch.Generator().manual_seed(1))
    opt = torch.optim.AdamW(idm.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        loss = action_fm_loss(idm, acts, dmask, state, emb, idm.visual_context(cur, fut), t=t, eps=eps)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_idm_ignores_nothing_it_should_see():
    """Changing the predicted future changes the velocity (the IDM reads z), and embodiment ids matter."""
    torch.manual_seed(0)
    idm = IDM(TINY)
    with torch.no_grad():
        for p in idm.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    cur, fut, acts, _, state, emb = _batch()
    t = torch.tensor([0.5, 0.5])
    v1 = idm(acts, t, state, emb, idm.visual_context(cur, fut))
    v2 = idm(acts, t, state, emb, idm.visual_context(cur, fut + 1))
    v3 = idm(acts, t, state, emb + 1, idm.visual_context(cur, fut))
    assert not torch.allclose(v1, v2) and not torch.allclose(v1, v3)


def test_context_encoder_reads_where_each_token_moved():
    """IDMConfig.context_blocks: the encoded context is [B, tokens, width]; it changes when only a
    future token moves (the delta feature), and the K/V cache still gives the plain sampler's actions."""
    import dataclasses

    cfg = dataclasses.replace(TINY, context_blocks=1)
    torch.manual_seed(0)
    idm = IDM(cfg)
    cur, fut, acts, dmask, state, emb = _batch()
    ctx = idm.visual_context(cur, fut)
    assert ctx.shape == (2, cfg.context_tokens, cfg.latent_channels)
    torch.nn.init.normal_(idm.ctx_out.weight, std=0.1)  # past init (zero residual): the encoder speaks
    ctx = idm.visual_context(cur, fut)
    moved = fut.clone()
    moved[:, 0, 2, 5] += 1.0  # one token of one future frame
    assert not torch.allclose(idm.visual_context(cur, moved), ctx)
    noise = torch.randn(2, cfg.action_tokens, cfg.action_dim)
    a = sample_actions(idm, state, emb, ctx, noise=noise, cache_context=True)
    b = sample_actions(idm, state, emb, ctx, noise=noise, cache_context=False)
    torch.testing.assert_close(a, b)
    torch.nn.init.normal_(idm.out.proj.weight, std=0.02)  # zero-init head: no gradient reaches the encoder
    loss = action_fm_loss(idm, acts, dmask, state, emb, idm.visual_context(cur, fut))
    loss.backward()
    assert idm.ctx_in.weight.grad is not None and idm.ctx_in.weight.grad.abs().sum() > 0


def test_a_config_without_context_blocks_loads_as_the_paper_idm():
    d = TINY.to_dict()
    d.pop("context_blocks")
    assert IDMConfig.from_dict(d).context_blocks == 0
