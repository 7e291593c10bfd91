"""recipes.checkpoints.extend_idm: an IDM extended with a context encoder holds the trained weights
and, before any training, gives exactly the actions of the IDM it extends."""

import pytest
import torch

from geact_server.policy import Policy
from recipes.checkpoints import extend_idm


def test_extended_idm_acts_like_the_original_until_trained(tmp_path):
    torch.manual_seed(0)
    p = Policy.from_preset("debug")
    torch.nn.init.normal_(p.idm.out.proj.weight, std=0.05)  # a "trained" IDM: non-zero actions
    src = p.save(tmp_path / "src")
    out = extend_idm(src, tmp_path / "ext", context_blocks=2)
    q = Policy.from_checkpoint(out)
    assert q.cfg.idm.context_blocks == 2 and len(q.idm.ctx_encoder) == 2
    cfg = p.cfg.idm
    cur = torch.randn(2, cfg.views, 1, cfg.tokens_per_frame, cfg.latent_channels)
    fut = torch.randn(2, cfg.views, cfg.frames - 1, cfg.tokens_per_frame, cfg.latent_channels)
    state = torch.randn(2, cfg.action_dim)
    a = p.inverse_dynamics(cur, fut, state, ["aloha", "aloha"], generator=torch.Generator().manual_seed(1))
    b = q.inverse_dynamics(cur, fut, state, ["aloha", "aloha"], generator=torch.Generator().manual_seed(1))
    assert a[0].abs().sum() > 0
    torch.testing.assert_close(a, b)
    for comp in ("coae", "svp"):  # the rest of the checkpoint is untouched
        for k, v in getattr(p, comp).state_dict().items():
            torch.testing.assert_close(getattr(q, comp).state_dict()[k], v)


def test_extend_refuses_an_idm_of_another_shape(tmp_path):
    src = Policy.from_preset("debug").save(tmp_path / "src")
    with pytest.raises(ValueError, match="does not fit"):
        extend_idm(src, tmp_path / "ext", width=64, heads=2)
