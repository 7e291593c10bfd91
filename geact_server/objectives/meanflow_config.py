"""Conditional MeanFlow configuration: the typed, frozen `MeanFlowConfig` (appendix B.3: the
instantaneous share, time shift, correction clamp, adaptive weighting, conditioning noise). The
objective lives in `objectives/meanflow.py`.

Pure Python on purpose: no torch, so reading a config or a preset (`geact_server.presets`, a
checkpoint's config.json) stays light (as `models/coae_config.py` does for the CoAE).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from geact_server.validation import require


@dataclass(frozen=True)
class MeanFlowConfig:
    p_instant: float = 0.75  # share of samples with r = t (plain flow matching), App. B.3
    shift: float = 2.7  # s(x) = shift*x / (1 + (shift-1)*x)
    clamp: float = 5.0  # element-wise clamp of the detached correction
    adaptive_c: float = 0.1  # per-sample L / sg(L + c)
    cond_noise_max: float = 0.1  # conditioning latents mixed with noise at U[0, 0.1]

    def __post_init__(self) -> None:
        o = "MeanFlowConfig"
        require(0.0 <= self.p_instant <= 1.0, o, "p_instant", "in [0, 1]", self.p_instant)
        require(self.shift > 0, o, "shift", "> 0", self.shift)
        require(self.clamp > 0, o, "clamp", "> 0", self.clamp)
        require(self.adaptive_c > 0, o, "adaptive_c", "> 0", self.adaptive_c)
        require(0.0 <= self.cond_noise_max <= 1.0, o, "cond_noise_max", "in [0, 1]", self.cond_noise_max)

    def to_dict(self) -> dict:
        return asdict(self)
