"""A Policy stand-in with the debug preset's real config (so the workers' shape checks are the
real ones) and stage functions that answer at once. The worker runtime (receivers, batching,
compute thread, replies, counters) runs unchanged on top of it, so thousands of generated stage
requests cost seconds instead of model time. Outputs follow their inputs (a huge input overflows
to a non-finite action) so overflow handling is exercised too."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Optional

import torch

from geact_server.models.vlm import GroundingOutput
from geact_server.presets import get_preset


class FakePolicy:
    def __init__(self) -> None:
        self.cfg = get_preset("debug")
        window = self.cfg.vlm.text_window
        # One token per character: a 1,000-character instruction exceeds the 192-token window,
        # as a real tokenizer would.
        self.vlm = SimpleNamespace(text_window=window, count_tokens=len)
        self.device = torch.device("cpu")
        self.model_name = "geact-fake"

    def ground(self, images: torch.Tensor, instructions: list[str]) -> GroundingOutput:
        c, b = self.cfg, images.shape[0]
        states = torch.zeros(b, c.svp.vlm_states, c.vlm.text_window, c.svp.vlm_dim)
        return GroundingOutput(states, torch.ones(b, c.vlm.text_window, dtype=torch.bool))

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        b, v = images.shape[:2]
        return torch.zeros(b, v, 1, self.cfg.idm.tokens_per_frame, self.cfg.coae.latent_channels)

    def plan(self, latents: torch.Tensor, grounding: GroundingOutput,
             generator: Optional[torch.Generator] = None) -> torch.Tensor:
        return latents.expand(-1, -1, 6, -1, -1).clone()

    def inverse_dynamics(self, current, future, state, embodiments, generator=None):
        b = current.shape[0]
        # As in a network, a large enough input overflows float32: |future| > 3.4e8 gives inf actions.
        gain = (future.float().abs().amax(dim=(1, 2, 3, 4)) * 1e30).view(b, 1, 1)
        dense = state.float().view(b, 1, 32).repeat(1, self.cfg.idm.dense, 1) + gain
        return dense, torch.zeros(b, 2, 32)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return torch.zeros(*latents.shape[:-2], 8, 8, 3, dtype=torch.uint8)
