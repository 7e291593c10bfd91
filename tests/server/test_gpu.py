"""Paper-scale checks that need a CUDA device (skipped on CPU-only machines and in CI)."""

import pytest
import torch

from geact_server.models.svp import SVP
from geact_server.objectives.meanflow import meanflow_loss
from geact_server.presets import get_preset
from geact_server.sampling import one_step

pytestmark = pytest.mark.gpu


def _paper_svp():
    cfg = get_preset("paper").svp
    with torch.device("cuda"):
        return SVP(cfg).to(torch.bfloat16), cfg


def test_paper_svp_one_step_on_cuda_passes_conditioning_through():
    svp, cfg = _paper_svp()
    cur = torch.randn(1, cfg.views, 1, cfg.tokens_per_frame, cfg.latent_channels, device="cuda", dtype=torch.bfloat16)
    ctx = torch.randn(1, 24, cfg.width, device="cuda", dtype=torch.bfloat16)
    with torch.no_grad():
        z = one_step(svp, cur, ctx)
    assert z.shape == (1, cfg.views, cfg.frames, cfg.tokens_per_frame, cfg.latent_channels)
    assert torch.equal(z[:, :, :1], cur)


def test_paper_meanflow_step_runs_on_cuda_with_math_attention():
    """On CUDA only the MATH SDPA path is JVP-safe (docs/design.md); the loss must run and backprop."""
    svp, cfg = _paper_svp()
    b = 1
    z = torch.randn(b, cfg.views, cfg.frames, cfg.tokens_per_frame, cfg.latent_channels, device="cuda",
                    dtype=torch.bfloat16)
    fm = torch.zeros(b, cfg.frames, device="cuda")
    fm[:, 1:] = 1
    ctx = torch.randn(b, 24, cfg.width, device="cuda", dtype=torch.bfloat16)
    out = meanflow_loss(svp, z, fm, ctx, None)
    out.loss.backward()
    assert torch.isfinite(out.loss)
    assert svp.u_out.proj.weight.grad is not None
