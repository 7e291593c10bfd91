"""TrainingData: a torch Dataset of appendix-B.2 samples, and the seeded resumable sampler.

Every draw is keyed by its global stream position p: the sampler maps p to an index row (epoch
permutations seeded by (seed, epoch)) and the dataset seeds the clip-end jitter and the
per-sample noise seed from (seed, p). So a run resumed at position p sees exactly the samples an
uninterrupted run would, whatever the batch split across DDP ranks.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from geact_proto import IMAGE_SIZE, get_embodiment, letterbox

from geact_server.data.samples import SampleConfig, build_index, clip_end, sample_indices
from geact_server.normalization import NormStats, dim_mask
from geact_server.schedule import ScheduleConfig


def resize_frames(frames: np.ndarray, size: tuple[int, int] = IMAGE_SIZE) -> torch.Tensor:
    """uint8 [K, H, W, 3] -> uint8 [K, 256, 384, 3] (App. B.2: frames are 256x384), letterboxed:
    the aspect ratio kept, then zero padding (geact_proto.letterbox), exactly as the gateway treats
    a served frame, so the model trains on the pixels it is later served."""
    return torch.from_numpy(np.ascontiguousarray(letterbox(frames, size)))


def position_seed(seed: int, position: int, stream: int = 0) -> int:
    """A 31-bit seed from (seed, stream position, purpose): independent streams, no global RNG."""
    ss = np.random.SeedSequence([int(seed), int(position), int(stream)])
    return int(ss.generate_state(1, dtype=np.uint32)[0] >> 1)


class TrainingData(torch.utils.data.Dataset):
    """Keys are (row, position) pairs from ResumableSampler. A sample is a dict:

    frames uint8 [V, F, 256, 384, 3] (F = 7; 1 for phase coae) in the embodiment's view order, or
    latents [V, F, N, C] when a LatentCache is given (plus head uint8 [256, 384, 3], the VLM's view,
    for phases svp and cotrain unless head_frame=False); actions [54, 32] standardized and
    zero-padded; state [32]; dim_mask bool [32]; embodiment long; instruction str ("" if none);
    frame_index long [F]; seed long (per-sample noise seed).
    """

    def __init__(self, sources: Sequence, phase: str, schedule: ScheduleConfig, norm: dict[str, NormStats],
                 embodiments: Sequence[str], seed: int = 0, cfg: SampleConfig = SampleConfig(),
                 latent_cache=None, keep_decoded: int = 0, head_frame: bool = True,
                 episode_weights: dict[tuple[int, int], int] | None = None):
        self.sources, self.phase, self.schedule, self.cfg = list(sources), phase, schedule, cfg
        self.norm, self.embodiments, self.seed = norm, tuple(embodiments), int(seed)
        self.cache, self.keep_decoded = latent_cache, keep_decoded
        # False for a text-only VLM (it never reads the head frame): no video decoded for it.
        self.head_frame = head_frame
        # [M, 4]; an episode of weight k repeats its rows k times (geact_server/data/weights.py)
        self.index = build_index(self.sources, phase, cfg, schedule, episode_weights)
        self._decoded: OrderedDict = OrderedDict()
        for s in self.sources:
            if s.embodiment not in self.embodiments:
                raise ValueError(f"{s.root}: embodiment {s.embodiment!r} is not in the model's {self.embodiments}")

    def __len__(self) -> int:
        return len(self.index)

    # -- frames --------------------------------------------------------------------------------

    def _frames(self, si: int, e: int, view: str, idx: list[int]) -> torch.Tensor:
        src = self.sources[si]  # Source.frames maps the model's view to the dataset's camera name
        if not self.keep_decoded:
            return resize_frames(src.frames(e, view, idx))
        key = (si, e, view)
        if key not in self._decoded:
            self._decoded[key] = resize_frames(src.frames(e, view))
            while len(self._decoded) > self.keep_decoded * len(self.sources[si].views):
                self._decoded.popitem(last=False)
        return self._decoded[key][idx]

    # -- one sample ----------------------------------------------------------------------------

    def indices(self, row: int, position: int) -> dict:
        """Indices of the sample (no decoding): what the tests check against eq. 6."""
        si, e, f0, seg = (int(v) for v in self.index[row])
        ds = self.sources[si].ds
        if self.phase == "coae":
            return {"source": si, "episode": e, "f0": f0, "frames": [f0], "clip_len": 0, "segment": seg}
        rng = np.random.default_rng([self.seed, int(position), 1])  # clip-end jitter stream
        segs = sorted(ds.segments(e), key=lambda s: s.start)
        t = clip_end(f0, ds.length(e), segs, None if seg < 0 else seg, rng, self.cfg, self.schedule)
        out = sample_indices(f0, t, self.schedule)
        out.update(source=si, episode=e, f0=f0, clip_len=t, segment=seg,
                   instruction=segs[seg].instruction if seg >= 0 else "")
        return out

    def __getitem__(self, key) -> dict:
        row, position = key
        p = self.indices(row, position)
        src = self.sources[p["source"]]
        ds, spec = src.ds, get_embodiment(src.embodiment)
        norm = self.norm[src.embodiment]
        sample = {"embodiment": torch.tensor(self.embodiments.index(src.embodiment)),
                  "dim_mask": dim_mask(src.embodiment), "instruction": p.get("instruction", ""),
                  "frame_index": torch.tensor(p["frames"]), "seed": torch.tensor(position_seed(self.seed, position)),
                  "position": torch.tensor(int(position))}
        if self.cache is not None and self.phase != "coae":
            sample["latents"] = torch.stack([self.cache.get(p["source"], p["episode"], v, p["frames"])
                                             for v in spec.views])  # [V, F, N, C]
            if self.phase in ("svp", "cotrain") and self.head_frame:  # the VLM still sees the head frame
                sample["head"] = self._frames(p["source"], p["episode"], spec.views[0], [p["f0"]])[0]
        else:
            sample["frames"] = torch.stack([self._frames(p["source"], p["episode"], v, p["frames"])
                                            for v in spec.views])  # [V, F, H, W, 3]
        d = self.schedule.horizon + self.schedule.n_sparse
        actions, state = torch.zeros(d, norm.action_mean.numel()), torch.zeros(norm.state_mean.numel())
        has_actions = ds.has_action and self.phase != "coae"
        if ds.has_state:
            state[: spec.dof] = torch.from_numpy(ds.state(p["episode"])[p["f0"]])
        if has_actions:
            a = ds.action(p["episode"])
            rows = p["dense_actions"] + p["sparse_actions"]
            actions[:, : spec.dof] = torch.from_numpy(a[rows])
            actions = norm.normalize_actions(actions, state) * sample["dim_mask"]  # state: delta origin
        if ds.has_state:
            state = norm.normalize_state(state) * sample["dim_mask"]
        sample.update(actions=actions.float(), state=state.float(), has_actions=torch.tensor(bool(has_actions)))
        return sample


def collate(samples: list[dict]) -> dict:
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        out[k] = vals if isinstance(vals[0], str) else torch.stack(vals)
    return out


class ResumableSampler:
    """Infinite batch sampler over `n` rows: epoch e is a permutation seeded by (seed, e); global
    batch b covers stream positions [b*G, (b+1)*G) and rank r takes its contiguous slice. Yields
    lists of (row, position) keys; `state_dict()` is the next global batch number."""

    def __init__(self, n: int, batch_size: int, seed: int = 0, rank: int = 0, world: int = 1, start_batch: int = 0):
        if n < 1 or batch_size < 1:
            raise ValueError(f"ResumableSampler: expected n >= 1 and batch_size >= 1, got {n}, {batch_size}")
        self.n, self.batch_size, self.seed, self.rank, self.world = n, batch_size, int(seed), rank, world
        self.next_batch = int(start_batch)
        self._perm_epoch, self._perm = -1, None

    def _row(self, position: int) -> int:
        epoch = position // self.n
        if epoch != self._perm_epoch:
            g = torch.Generator().manual_seed(position_seed(self.seed, epoch, stream=2))
            self._perm, self._perm_epoch = torch.randperm(self.n, generator=g), epoch
        return int(self._perm[position % self.n])

    def batch(self, b: int) -> list[tuple[int, int]]:
        g = self.batch_size * self.world
        start = b * g + self.rank * self.batch_size
        return [(self._row(p), p) for p in range(start, start + self.batch_size)]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        while True:
            b = self.next_batch
            self.next_batch += 1
            yield self.batch(b)

    def state_dict(self) -> dict:
        return {"next_batch": self.next_batch, "n": self.n, "batch_size": self.batch_size, "seed": self.seed,
                "world": self.world}

    def load_state_dict(self, d: dict) -> None:
        for k in ("n", "batch_size", "seed", "world"):
            if d[k] != getattr(self, k):
                raise ValueError(f"ResumableSampler: cannot resume, {k} was {d[k]}, now {getattr(self, k)} "
                                 f"(dataset, --batch, --seed and world size must match the interrupted run)")
        self.next_batch = int(d["next_batch"])
