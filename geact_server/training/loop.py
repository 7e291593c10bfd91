"""The training loop shared by all phases: data -> phase.backward -> (all-reduce) -> clip -> AdamW,
a JSONL log of every loss term, a progress bar (progress.py), periodic checkpoints, exact resume and
a stop between steps on SIGTERM/Ctrl-C (stop.py). The run's config is TrainConfig (config.py).

    <out>/log.jsonl                         one line per logged step
    <out>/checkpoints/step-0000100/         Policy checkpoint (Policy.save) + train_state.{json,safetensors}
    <out>/latest.json                       {"step": 100, "path": "checkpoints/step-0000100"}
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path

import torch
import torch.distributed as dist

from geact_proto.atomic import remove_tree

from geact_server.checkpoint import latest_checkpoint, publish_directory, write_latest
from geact_server.data import LatentCache, ResumableSampler, TrainingData, collate, compute_norm_stats, open_sources
from geact_server.data.samples import SampleConfig
from geact_server.data.weights import load_episode_weights
from geact_server.normalization import NormStats
from geact_server.policy import Policy
from geact_server.training.config import NEEDS_VLM, PHASE_DEFAULTS, TrainConfig
from geact_server.training.optim import GRAD_CLIP, build_optimizer, lr_at, set_lr
from geact_server.training.phases import PHASE_CLASSES, CoAEPhase, compute_latent_stats
from geact_server.training.progress import CountBar, StepBar
from geact_server.training.state import load_train_state, module_state, optimizer_load, restore_rng, save_train_state
from geact_server.training.stop import StopRequest, TrainingStopped

__all__ = ["PHASE_DEFAULTS", "TrainConfig", "Trainer", "TrainingStopped", "init_distributed", "train"]


class Trainer:
    def __init__(self, cfg: TrainConfig, policy: Policy | None = None):
        self.cfg = cfg
        self.world = dist.get_world_size() if dist.is_initialized() else 1
        self.rank = dist.get_rank() if dist.is_initialized() else 0
        local = int(os.environ.get("LOCAL_RANK", 0))
        self.device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
        self.out = Path(cfg.out)
        torch.manual_seed(cfg.seed)
        # 1. data first: a broken dataset fails before any model is built
        self.sources = open_sources(cfg.data, cfg.embodiment)
        # 2. policy
        comps = ("coae", "svp", "idm") + (("vlm",) if cfg.phase in NEEDS_VLM else ())
        if policy is None:
            policy = (Policy.from_checkpoint(cfg.init, components=comps) if cfg.init
                      else Policy.from_preset(cfg.preset, seed=cfg.seed, components=comps))
        notes = list(cfg.notes)
        if cfg.init_dcae and not cfg.resume:  # Sec. 3.1: CoAE starts from DC-AE (a resume reloads its own)
            from geact_server.models.coae import CoAE

            policy.coae = CoAE.from_dcae(cfg.init_dcae, policy.cfg.coae, init=cfg.dcae_transfer,
                                         generator=torch.Generator().manual_seed(cfg.seed))
            notes.append(f"CoAE initialized from the DC-AE at {cfg.init_dcae} ({cfg.dcae_transfer} transfer)")
        self.policy = policy.to(self.device)
        self._install_norm_stats()
        # 3. phase, samples, optimizers
        self.phase = self._build_phase()
        self.phase.notes[:0] = notes  # into the start event of log.jsonl, and printed once
        if self.rank == 0:
            for note in self.phase.notes:
                print(f"note: {note}", file=sys.stderr, flush=True)
        cache = None
        if cfg.latent_cache and cfg.phase != "coae":
            cache = LatentCache(cfg.latent_cache, self.policy.coae, self.sources)
            if self.rank == 0:
                with CountBar("latent cache", "episodes", cfg.progress) as bar:
                    cache.build(progress=bar.update)
            if dist.is_initialized():
                dist.barrier()
        self.data = TrainingData(self.sources, cfg.phase, self.policy.cfg.schedule, self.policy.norm,
                                 self.policy.cfg.embodiments, seed=cfg.seed, cfg=SampleConfig(),
                                 latent_cache=cache, keep_decoded=cfg.keep_decoded,
                                 head_frame=getattr(getattr(self.policy, "vlm", None), "sees_image", True),
                                 episode_weights=(load_episode_weights(cfg.episode_weights, self.sources)
                                                  if cfg.episode_weights else None))
        if cfg.samples:
            self.data = self._with_samples(self.data)
        self.sampler = ResumableSampler(len(self.data), cfg.batch, cfg.seed, self.rank, self.world)
        zero1 = cfg.zero1 if cfg.zero1 is not None else (cfg.preset == "paper" and self.world > 1)
        self.zero1 = bool(zero1 and self.world > 1)
        self.param_groups = self.phase.param_groups()
        self.optimizers = {n: build_optimizer(ps, cfg.lr, self.zero1) for n, ps in self.param_groups.items()}
        self._wrap_ddp()
        self.step = 0
        self._loader, self._loader_step = None, 0  # --workers: built by the first next_batch
        if cfg.resume:
            self._resume()

    # -- setup ---------------------------------------------------------------------------------

    def _install_norm_stats(self) -> None:
        """Stats computed from the data, unless the init checkpoint already carries non-identity
        stats for that embodiment (the downstream phases must use the stats the IDM was trained on)."""
        pc = self.policy.cfg
        computed = compute_norm_stats(self.sources, pc.action_frame, pc.schedule.horizon)
        ident = NormStats.identity()
        for emb, st in computed.items():
            old = self.policy.norm.get(emb)
            # stats of another action frame (absolute vs delta) describe other targets: recompute
            keep = (old is not None and not old.same_as(ident)
                    and torch.equal(old.delta_mask, st.delta_mask))
            if not keep:
                self.policy.norm[emb] = st

    def _with_samples(self, data):
        """Demonstrations followed by the pre-encoded samples (DAgger), one sampler over both."""
        from geact_server.data.latent_samples import Concat, LatentSamples

        if self.cfg.phase != "idm":
            raise ValueError(f"TrainConfig.samples: only for phase idm, got phase {self.cfg.phase!r}")
        if data.cache is None:  # pre-encoded samples batch with latents, not with decoded frames
            raise ValueError("TrainConfig.samples: needs --latent-cache, so demonstrations come as latents too")
        extra = LatentSamples(self.cfg.samples, self.policy.norm, self.policy.cfg.embodiments,
                              data.cache.key, seed=self.cfg.seed,  # the CoAE's sha256, hashed once
                              action_dim=self.policy.cfg.idm.action_dim)
        share = self.cfg.samples_share
        repeat = max(1, round(share / (1 - share) * len(data) / len(extra)))
        if self.rank == 0:
            got = repeat * len(extra) / (len(data) + repeat * len(extra))
            print(f"note: {len(data)} demonstration samples + {len(extra)} pre-encoded samples from "
                  f"{self.cfg.samples} (repeated {repeat}x: {got:.0%} of the draws)", file=sys.stderr, flush=True)
        return Concat([data] + [extra] * repeat)

    def _build_phase(self):
        cfg, p = self.cfg, self.policy
        if cfg.phase == "coae":
            teachers, notes = {}, []
            if cfg.teachers:
                from dataclasses import replace

                from geact_server.models.teachers import fit_align_heads, load_teacher

                teachers = {n: load_teacher(n, d, vlm_cfg=p.cfg.vlm, device=self.device)
                            for n, d in cfg.teachers.items()}
                notes = fit_align_heads(p.coae, teachers)  # each head sized by its teacher's real features
                p.cfg = replace(p.cfg, coae=p.coae.cfg)    # checkpoints then rebuild the same heads
            phase = CoAEPhase(p, adv_weight=cfg.adv_weight, lpips_path=cfg.lpips, teachers=teachers,
                              colour_weight=cfg.colour_weight,
                              disc_channels=min(32, p.cfg.coae.block_out_channels[1] * 2))
            phase.notes.extend(notes)
            return phase
        if cfg.phase == "svp":
            return PHASE_CLASSES["svp"](p, p_goal=cfg.p_goal)
        if cfg.phase == "idm":
            return PHASE_CLASSES["idm"](p)
        return PHASE_CLASSES["cotrain"](p, variant=cfg.variant, seed=cfg.seed, rank=self.rank)

    def _wrap_ddp(self) -> None:
        if self.world > 1 and not self.phase.manual_sync:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.phase.ddp = DDP(self.phase.loss_module, device_ids=ids)

    def autocast(self):
        if not self.cfg.bf16:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    # -- one step ------------------------------------------------------------------------------

    def next_batch(self) -> dict:
        """The batch of step `self.step`: built here, or with --workers N by N data-loader processes
        ahead of the step (the same batch: a sample depends only on its key) for steps < cfg.steps."""
        if self.cfg.workers == 0 or self.step >= self.cfg.steps:
            return collate([self.data[k] for k in self.sampler.batch(self.step)])
        if self._loader is None or self._loader_step != self.step:  # first use (after a resume), or a jump
            self.close_loader()
            self._loader = iter(torch.utils.data.DataLoader(
                self.data, batch_sampler=_BatchKeys(self.sampler, self.step, self.cfg.steps), collate_fn=collate,
                num_workers=self.cfg.workers, worker_init_fn=_loader_worker_init,
                pin_memory=self.device.type == "cuda"))
            self._loader_step = self.step
        self._loader_step += 1
        return next(self._loader)

    def close_loader(self) -> None:
        """Stop the data-loader processes (--workers); the next batch starts new ones."""
        loader, self._loader = self._loader, None
        if loader is not None and hasattr(loader, "_shutdown_workers"):
            loader._shutdown_workers()

    def zero_grad(self) -> None:
        for o in self.optimizers.values():
            o.zero_grad(set_to_none=True)

    def sync_grads(self) -> None:
        """Average gradients across ranks (phases that DDP does not wrap)."""
        if self.world == 1 or not self.phase.manual_sync:
            return
        for params in self.param_groups.values():
            grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
            flat = torch.cat([g.reshape(-1) for g in grads])
            dist.all_reduce(flat)
            flat /= self.world
            i = 0
            for p, g in zip(params, grads, strict=True):
                p.grad = flat[i:i + g.numel()].view_as(g).clone()
                i += g.numel()

    def compute_grads(self, batch: dict) -> dict[str, float]:
        self.zero_grad()
        losses = self.phase.backward(batch, self.autocast)
        self.sync_grads()
        return losses

    def train_step(self) -> dict:
        cfg = self.cfg
        t0 = time.perf_counter()
        batch = self.next_batch()
        lr = lr_at(self.step, cfg.lr, cfg.warmup, cfg.steps, cooldown=cfg.cooldown)
        losses = self.compute_grads(batch)
        norms = {}
        for name, opt in self.optimizers.items():
            set_lr(opt, lr)
            norms[name] = float(torch.nn.utils.clip_grad_norm_(self.param_groups[name], GRAD_CLIP))
            opt.step()
        self.step += 1
        dt = time.perf_counter() - t0
        rec = {"step": self.step, **losses, "lr": lr, "grad_norm": norms[next(iter(norms))],
               **{f"grad_norm_{k}": v for k, v in list(norms.items())[1:]},
               "samples_per_s": cfg.batch * self.world / dt, "step_s": dt}
        return rec

    # -- checkpoints ---------------------------------------------------------------------------

    def _optim_states(self) -> dict:
        out = {}
        for name, opt in self.optimizers.items():
            if self.zero1:
                opt.consolidate_state_dict(to=0)
                out[name] = opt.state_dict() if self.rank == 0 else None
            else:
                out[name] = opt.state_dict()
        return out

    def save(self) -> Path | None:
        if self.cfg.phase == "coae":  # corpus statistics of the current encoder (eq. 1's standardization)
            mean, std = compute_latent_stats(self.policy.coae, self.data, self.cfg.latent_stats_samples)
            self.policy.coae.set_latent_stats(mean, std)
        optim = self._optim_states()
        if self.rank != 0:
            return None
        ckpts = self.out / "checkpoints"
        d = ckpts / f"step-{self.step:07d}"
        # Written under a hidden name, then renamed: a save that dies midway (disk full, a kill) leaves no
        # step-* folder that pruning would count as the newest, and latest.json moves only after it.
        # left by a save, or a pruning, that was killed
        for stale in [*ckpts.glob(".step-*.partial"), *ckpts.glob(".step-*.deleting")]:
            shutil.rmtree(stale, ignore_errors=True)
        staged = ckpts / f".{d.name}.partial"
        try:
            self.policy.save(staged)
            gens = self.phase.generators() if hasattr(self.phase, "generators") else {}
            sampler = {k: v for k, v in self.sampler.state_dict().items() if k != "next_batch"}
            save_train_state(staged, self.step, {"next_batch": self.step, **sampler}, optim, gens,
                             self.phase.modules(), _jsonable(asdict(self.cfg)))
        except BaseException:
            shutil.rmtree(staged, ignore_errors=True)
            raise
        publish_directory(staged, d)
        write_latest(self.out, self.step, d)
        old = sorted(ckpts.glob("step-*"))[:-self.cfg.keep_checkpoints]
        for o in old:  # renamed away first: a kill mid-delete never leaves a half step-* folder
            remove_tree(o)
        return d

    def _resume(self) -> None:
        latest = self.out / "latest.json"
        if not latest.is_file():
            raise FileNotFoundError(f"--resume: {latest} not found (nothing to resume in {self.out})")
        d = latest_checkpoint(self.out)
        meta, tensors = load_train_state(d)
        ck = Policy.from_checkpoint(d, components=("coae", "svp", "idm"))
        for comp in ("coae", "svp", "idm"):
            getattr(self.policy, comp).load_state_dict(getattr(ck, comp).state_dict())
        self.policy.norm = ck.norm
        self.data.norm = ck.norm
        for name, m in self.phase.modules().items():
            m.load_state_dict(module_state(tensors, name))
        for name, opt in self.optimizers.items():
            opt.load_state_dict(optimizer_load(name, meta["optim"][name], tensors))
        self.sampler.load_state_dict({**meta["sampler"], "world": self.world})
        restore_rng(meta, tensors, self.phase.generators() if hasattr(self.phase, "generators") else {})
        self.step = int(meta["step"])
        if isinstance(self.phase, CoAEPhase):
            self.phase.step_idx = self.step

    # -- run -----------------------------------------------------------------------------------

    def run(self) -> Path:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        log = open(self.out / "log.jsonl", "a") if self.rank == 0 else None
        if log:
            log.write(json.dumps({"event": "start", "phase": cfg.phase, "preset": self.policy.cfg.name,
                                  "step": self.step, "world": self.world, "samples": len(self.data),
                                  "notes": self.phase.notes, "config": _jsonable(asdict(cfg))}) + "\n")
        bar = StepBar(cfg.phase, cfg.steps, self.step) if (cfg.progress and self.rank == 0) else None
        stop = StopRequest()
        last_save = time.monotonic()
        try:
            while self.step < cfg.steps:
                rec = self.train_step()
                if log and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
                    log.write(json.dumps(rec) + "\n")
                    log.flush()
                if bar:
                    bar.update(rec)
                timed = cfg.ckpt_minutes > 0 and time.monotonic() - last_save >= 60 * cfg.ckpt_minutes
                if self.step % cfg.ckpt_every == 0 or self.step == cfg.steps or timed or stop.signal:
                    self.save()
                    last_save = time.monotonic()
                if stop.signal:
                    if log:
                        log.write(json.dumps({"event": "stopped", "signal": stop.name, "step": self.step}) + "\n")
                    raise TrainingStopped(stop.signal, self.step)
        finally:
            self.close_loader()
            stop.restore()
            if bar:
                bar.close()
            if log:
                log.close()
        return latest_checkpoint(self.out) or self.out


class _BatchKeys(torch.utils.data.Sampler):
    """The sampler's batches of steps [start, stop), in order: a DataLoader batch_sampler."""

    def __init__(self, sampler: ResumableSampler, start: int, stop: int):
        self.sampler, self.start, self.stop = sampler, start, stop

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self):
        return (self.sampler.batch(b) for b in range(self.start, self.stop))


def _loader_worker_init(_worker_id: int) -> None:
    """Ctrl-C is the training process's to handle (finish the step, checkpoint): a data-loader
    process that took it too would exit and fail the step in flight."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=str))


def init_distributed() -> None:
    """torchrun sets WORLD_SIZE/RANK/MASTER_ADDR; NCCL on GPUs, gloo on CPU."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        dist.init_process_group(backend)


def train(cfg: TrainConfig) -> Path:
    init_distributed()
    return Trainer(cfg).run()
