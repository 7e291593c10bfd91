"""recipes.label_error: the IDM's distance from stored expert labels, per task, first call / later, per arm.
Labels made from the IDM's own chunk read back as ~0; a 0.1 rad offset on the picking arm reads back
as 0.1 there and ~0 on the idle arm."""

from __future__ import annotations

import dataclasses

import torch

from geact_server.data.cache import coae_hash
from geact_server.data.latent_samples import SampleWriter
from geact_server.policy import Policy
from recipes import label_error


def _write(root, policy: Policy, offset: float) -> None:
    cfg = policy.cfg
    g = torch.Generator().manual_seed(0)
    writer = SampleWriter(root, "aloha", coae_hash(policy.coae))
    for episode in range(2):
        for _call in range(2):
            # fp16-exact latents: the writer stores f16, so the IDM reads back what it was given here
            lat = torch.randn(cfg.idm.views, 7, cfg.idm.tokens_per_frame, cfg.idm.latent_channels,
                              generator=g).half().float()
            state = torch.zeros(1, cfg.idm.action_dim)
            state[0, :14] = torch.randn(14, generator=g) * 0.1
            dense, sparse = policy.inverse_dynamics(lat[None, :, :1], lat[None, :, 1:], state, ["aloha"],
                                                    noise_scale=0.0)
            dense = dense[0, :, :14].numpy().copy()
            dense[:, 7:13] += offset  # the picking arm of a right-arm task
            writer.add(lat[:, :1], lat[:, 1:], state[0, :14].numpy(), dense, sparse[0, :, :14].numpy(),
                       frame_index=[0, 13, 26, 39, 52, 76, 100])
        writer.end_episode(f"pick-red-cube-right:{1_000_000 + episode}")


def test_label_error_reads_back_the_offset(tmp_path, capsys):
    base = Policy.from_preset("debug")
    policy = Policy(dataclasses.replace(base.cfg, idm_noise=0.0))
    policy.load_state_dict(base.state_dict())
    policy.norm = base.norm
    ckpt = policy.save(tmp_path / "ckpt")
    for name, offset in (("same", 0.0), ("off", 0.1)):
        _write(tmp_path / name, policy, offset)
        assert label_error.main(["--checkpoint", str(ckpt), "--samples", str(tmp_path / name)]) == 0
        rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| pick-red-cube-right")]
        assert [r.split(" | ")[1:3] for r in rows] == [["first", "2"], ["later", "2"]]
        for r in rows:
            pick, idle = (float(x) for x in r.split(" | ")[3:5])
            assert abs(pick - offset) < 1e-3 and idle < 1e-3, r
