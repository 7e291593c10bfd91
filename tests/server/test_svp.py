"""SVP + conditional MeanFlow: JVP exactness, conditioning pass-through, masking, overfitting."""

import dataclasses

import pytest
import torch
from torch.func import jvp

from geact_server.models.attention import jvp_safe_attention
from geact_server.models.svp import SVP
from geact_server.models.svp_config import SVPConfig
from geact_server.objectives.meanflow import conditional_path, meanflow_loss, sample_times, shift_time
from geact_server.objectives.meanflow_config import MeanFlowConfig
from geact_server.presets import get_preset
from geact_server.sampling import euler_v, one_step
from geact_server.validation import ConfigError

TINY = SVPConfig(latent_channels=8, width=32, heads=2, shared_blocks=2, head_blocks=1, vlm_states=3, vlm_dim=16,
                 gate_hidden=16, freq_dim=16, null_text_tokens=2)


def _perturbed(cfg=TINY, dtype=torch.float64, seed=0) -> SVP:
    """A model whose zero-initialized parts are perturbed, so u depends on every input."""
    torch.manual_seed(seed)
    m = SVP(cfg).to(dtype)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return m


def _inputs(cfg=TINY, b=2, dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, cfg.views, cfg.frames, cfg.tokens_per_frame, cfg.latent_channels, generator=g, dtype=dtype)
    states = torch.randn(b, cfg.vlm_states, 6, cfg.vlm_dim, generator=g, dtype=dtype)
    mask = torch.ones(b, 6, dtype=torch.bool)
    mask[-1, 4:] = False
    fm = torch.zeros(b, cfg.frames, dtype=dtype)
    fm[:, cfg.cond_frames:] = 1
    return z, states, mask, fm


def test_jvp_matches_float64_central_differences():
    m = _perturbed()
    z, states, mask, fm = _inputs()
    ctx, cmask = m.context(states, mask)
    r = torch.tensor([0.2, 0.5], dtype=torch.float64)
    t = torch.tensor([0.7, 0.9], dtype=torch.float64)
    tan = torch.randn_like(z) * fm[:, None, :, None, None]  # eq. 12: tangent only on predicted slots

    def f(zz, tt):
        return m.u_forward(zz, r, tt, fm, ctx, cmask)

    with torch.no_grad(), jvp_safe_attention():
        _, d = jvp(f, (z, t), (tan, torch.ones_like(t)))
        h = 1e-6
        fd = (f(z + h * tan, t + h) - f(z - h * tan, t - h)) / (2 * h)
    assert d.abs().max() > 1e-2  # non-trivial derivative
    torch.testing.assert_close(d, fd, rtol=1e-6, atol=1e-7)


def test_conditioning_tokens_get_zero_time():
    """Changing t must not change the modulation of conditioning tokens (per-token times m*t)."""
    m = _perturbed()
    fm = torch.tensor([[0, 1, 1, 1, 1, 1, 1.0]], dtype=torch.float64)
    c1 = m._cond(torch.tensor([0.1], dtype=torch.float64), torch.tensor([0.3], dtype=torch.float64), fm)
    c2 = m._cond(torch.tensor([0.6], dtype=torch.float64), torch.tensor([0.9], dtype=torch.float64), fm)
    per = lambda c: c.reshape(1, TINY.views, TINY.frames, -1)  # noqa: E731
    assert torch.equal(per(c1)[:, :, 0], per(c2)[:, :, 0])
    assert not torch.allclose(per(c1)[:, :, 1], per(c2)[:, :, 1])


def test_conditional_path_keeps_conditioning_clean():
    z, _, _, fm = _inputs()
    eps = torch.randn_like(z)
    z_t, v_c, m = conditional_path(z, eps, torch.tensor([0.5, 1.0], dtype=torch.float64), fm)
    assert torch.equal(z_t[:, :, 0], z[:, :, 0])
    assert torch.equal(v_c[:, :, 0], torch.zeros_like(v_c[:, :, 0]))
    torch.testing.assert_close(z_t[1, :, 1:], eps[1, :, 1:])  # t = 1: pure noise


def test_conditioning_frames_get_no_loss():
    """Perturbing the u/v outputs on conditioning slots leaves the loss unchanged (eq. 16)."""
    m = _perturbed(dtype=torch.float32)
    z, states, mask, fm = _inputs(dtype=torch.float32)
    ctx, cmask = m.context(states, mask)
    kw = dict(r=torch.tensor([0.3, 0.6]), t=torch.tensor([0.5, 0.8]), eps=torch.randn_like(z),
              cfg=MeanFlowConfig(cond_noise_max=0.0))
    base = meanflow_loss(m, z, fm, ctx, cmask, **kw)
    orig = m.forward

    def poisoned(*a, **k):
        u, v = orig(*a, **k)
        bump = torch.zeros_like(u if u is not None else v)
        bump[:, :, 0] = 1e3
        return (None if u is None else u + bump), (None if v is None else v + bump)

    m.forward = poisoned
    try:
        out = meanflow_loss(m, z, fm, ctx, cmask, **kw)
    finally:
        m.forward = orig
    torch.testing.assert_close(out.loss, base.loss)


def test_one_step_passes_conditioning_bit_exactly():
    m = _perturbed(dtype=torch.float32)
    z, states, mask, _ = _inputs(dtype=torch.float32)
    ctx, cmask = m.context(states, mask)
    cur = z[:, :, :1] * 7.3 + 0.1
    out = one_step(m, cur, ctx, cmask, generator=torch.Generator().manual_seed(0))
    assert out.shape == z.shape
    assert torch.equal(out[:, :, :1], cur)
    out_e = euler_v(m, cur, ctx, cmask, steps=3)
    assert torch.equal(out_e[:, :, :1], cur)


def test_one_step_is_deterministic_given_noise():
    m = _perturbed(dtype=torch.float32)
    z, states, mask, _ = _inputs(dtype=torch.float32)
    ctx, cmask = m.context(states, mask)
    noise = torch.randn(2, TINY.views, TINY.frames - 1, TINY.tokens_per_frame, TINY.latent_channels)
    a = one_step(m, z[:, :, :1], ctx, cmask, noise=noise)
    b = one_step(m, z[:, :, :1], ctx, cmask, noise=noise)
    assert torch.equal(a, b)


def test_fresh_model_has_zero_time_derivative():
    """Zero-initialized time embedders (App. B.3): the JVP correction starts at exactly 0."""
    torch.manual_seed(0)
    m = SVP(TINY)
    z, states, mask, fm = _inputs(dtype=torch.float32)
    ctx, cmask = m.context(states, mask)
    r, t = torch.tensor([0.1, 0.2]), torch.tensor([0.6, 0.9])
    with torch.no_grad(), jvp_safe_attention():
        _, d = jvp(lambda tt: m.u_forward(z, r, tt, fm, ctx, cmask), (t,), (torch.ones_like(t),))
    assert torch.equal(d, torch.zeros_like(d))


def test_time_sampling_follows_appendix():
    cfg = MeanFlowConfig()
    r, t = sample_times(20000, cfg, generator=torch.Generator().manual_seed(0))
    assert ((0 <= r) & (r <= t) & (t <= 1)).all()
    share_equal = (r == t).float().mean().item()
    assert 0.73 < share_equal < 0.77
    assert shift_time(torch.tensor(1.0), 2.7) == 1.0 and shift_time(torch.tensor(0.0), 2.7) == 0.0
    assert torch.isclose(shift_time(torch.tensor(0.5), 2.7), torch.tensor(2.7 * 0.5 / (1 + 1.7 * 0.5)))


# ~25 s: make test stays under CI's 15 minutes; CI runs it right after (make test-slow), and
# test_training.py::test_phase_loss_falls[svp] keeps a short training check in make test.
@pytest.mark.slow
def test_svp_overfits_a_fixed_batch():
    cfg = dataclasses.replace(TINY, latent_grid=(2, 3))  # fewer tokens: the same code path, 4x cheaper
    torch.manual_seed(0)
    m = SVP(cfg)
    z, states, mask, fm = _inputs(cfg, dtype=torch.float32, b=2)
    r, t = sample_times(2, MeanFlowConfig(), generator=torch.Generator().manual_seed(3))
    eps = torch.randn(z.shape, generator=torch.Generator().manual_seed(4))
    opt = torch.optim.AdamW(m.parameters(), lr=1e-2)
    losses = []
    for _ in range(200):
        ctx, cmask = m.context(states, mask)
        out = meanflow_loss(m, z, fm, ctx, cmask, r=r, t=t, eps=eps, cfg=MeanFlowConfig(cond_noise_max=0.0))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.raw_u.item())
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_layer_gate_sized_from_config_and_rejects_mismatch():
    m = _perturbed(dtype=torch.float32)
    _, states, mask, _ = _inputs(dtype=torch.float32)
    ctx, alpha = m.gate(states, mask)
    assert alpha.shape == (2, TINY.vlm_states)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(2))
    with pytest.raises(ValueError, match="VLM states"):
        m.gate(states[:, :2], mask)


def test_context_window_cut_is_exact():
    """Cutting the padded window to the longest instruction changes nothing numerically."""
    m = _perturbed(dtype=torch.float64)
    z, states, mask, fm = _inputs()
    ctx, cmask = m.context(states, mask)
    assert ctx.shape[1] == int(mask.sum(1).max())
    full_ctx, _ = m.gate(states, mask)
    r, t = torch.tensor([0.1, 0.2], dtype=torch.float64), torch.tensor([0.6, 0.9], dtype=torch.float64)
    a, _ = m(z, r, t, fm, ctx, cmask, heads="u")
    b, _ = m(z, r, t, fm, full_ctx, mask, heads="u")
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_cross_view_every_third_block():
    cfg = get_preset("paper").svp
    cross = [i for i in range(cfg.blocks - cfg.head_blocks) if i % cfg.cross_view_every == 0]
    assert cross[:3] == [0, 3, 6] and cfg.cross_view_every == 3


def test_config_validation_names_field():
    with pytest.raises(ConfigError, match="SVPConfig.width"):
        SVPConfig(width=30, heads=4)
