"""Training data: sample construction per appendix B.2 (eq. 6 schedule, 52 dense + 2 sparse
actions, per-source standardization, 256x384 multi-view frames), a seeded resumable sampler, and
an optional CoAE latent cache. Reads episodes with the one LeRobot reader in `geact_proto.dataset`.

    source.py   a LeRobot folder + its embodiment, checked against the model (views, dof)
    samples.py  clip-end choice and eq. 6 frame/action indices (pure functions, tested)
    stats.py    per-embodiment state/action mean/std -> NormStats (stored in the checkpoint)
    dataset.py  TrainingData (torch Dataset), collate, ResumableSampler
    cache.py    LatentCache keyed by the CoAE weights' sha256
"""

from geact_server.data.cache import LatentCache, coae_hash
from geact_server.data.dataset import ResumableSampler, TrainingData, collate
from geact_server.data.samples import PHASES, NoUsableSamples, SampleConfig, clip_end, sample_indices
from geact_server.data.source import Source, open_sources
from geact_server.data.stats import compute_norm_stats

__all__ = ["LatentCache", "NoUsableSamples", "ResumableSampler", "PHASES", "SampleConfig", "Source", "TrainingData",
           "clip_end", "coae_hash", "collate", "compute_norm_stats", "open_sources", "sample_indices"]
