"""`geact train {coae,svp,idm,cotrain}`: added to the main app by `register(app)`."""

from __future__ import annotations

from typing import Optional

import typer

from geact_server.data.samples import STAGES
from geact_server.objectives.kaso import VARIANTS


def _teachers(items: list[str]) -> dict:
    out = {}
    for it in items:
        if "=" not in it:
            raise typer.BadParameter(f"expected NAME=DIR, got {it!r}", param_hint="--teacher")
        name, path = it.split("=", 1)
        out[name] = path
    return out


def register(app: typer.Typer) -> None:
    @app.command()
    def train(stage: str = typer.Argument(..., help=f"one of {list(STAGES)}"),
              preset: str = typer.Option("small", help="policy preset: paper, small, debug"),
              data: list[str] = typer.Option(..., help="LeRobot v3 dataset folder (repeat for several sources)"),
              out: str = typer.Option(..., help="output folder (log.jsonl, checkpoints/, latest.json)"),
              init: Optional[str] = typer.Option(None, help="start from this checkpoint (or a previous --out)"),
              steps: int = typer.Option(1000, min=1), resume: bool = typer.Option(False, help="continue <out>/latest"),
              batch: Optional[int] = typer.Option(None, min=1, help="per-process batch (default: the paper's)"),
              lr: Optional[float] = typer.Option(None), warmup: Optional[int] = typer.Option(None, min=0),
              cooldown: Optional[float] = typer.Option(
                  None, min=0, help="final linear decay of the rate to 0 over the last N steps, or this fraction "
                  "of --steps if < 1 (default: svp 0.1, App. B.3; other phases 0)"),
              bf16: bool = typer.Option(False, help="bf16 autocast"), seed: int = typer.Option(0),
              variant: str = typer.Option("kaso", help=f"cotrain only: one of {list(VARIANTS)}"),
              log_every: int = typer.Option(10, min=1), ckpt_every: int = typer.Option(500, min=1),
              ckpt_minutes: float = typer.Option(5.0, min=0, help="also checkpoint every M minutes of wall time"),
              adv_weight: float = typer.Option(0.1, min=0, help="coae: adversarial (PatchGAN) weight; 0 = off"),
              colour_weight: float = typer.Option(0.0, min=0, help="coae: saturation-weighted reconstruction term"),
              latent_stats_samples: int = typer.Option(256, min=1, help="coae: rows encoded for the latent statistics"),
              embodiment: Optional[str] = typer.Option(None, help="overrides info.json robot_type"),
              latent_cache: Optional[str] = typer.Option(None, help="folder of CoAE-encoded latents"),
              lpips: Optional[str] = typer.Option(None, help="coae: local LPIPS weights folder"),
              teacher: list[str] = typer.Option([], help="coae: NAME=DIR frozen alignment teacher (a local model "
                                                "folder, or NAME=vlm: the preset VLM's own vision tower)"),
              init_dcae: Optional[str] = typer.Option(None, help="coae: start from this local diffusers DC-AE "
                                                      "folder, widening its latent (Sec. 3.1)"),
              dcae_transfer: str = typer.Option("random", help="with --init-dcae: random (paper: new latent "
                                                "channels random) or copy (function-preserving)"),
              zero1: Optional[bool] = typer.Option(None, "--zero1/--no-zero1", help="ZeRO-1 (default: paper preset)"),
              workers: int = typer.Option(0, min=0, hidden=True),
              keep_decoded: int = typer.Option(0, min=0, help="episodes kept decoded in memory"),
              progress: bool = typer.Option(True, "--progress/--no-progress")) -> None:
        """Train one phase (App. B recipes); multi-GPU: `torchrun --nproc-per-node N -m geact_cli train ...`."""
        from geact_proto.dataset import DatasetError

        from geact_server.data.samples import NoUsableSamples
        from geact_server.registry import UnknownNameError
        from geact_server.training.loop import TrainConfig, TrainingStopped
        from geact_server.training.loop import train as run

        if stage not in STAGES:
            raise typer.BadParameter(f"expected one of {list(STAGES)}, got {stage!r}", param_hint="STAGE")
        if variant not in VARIANTS:
            raise typer.BadParameter(f"expected one of {list(VARIANTS)}, got {variant!r}", param_hint="--variant")
        try:
            cfg = TrainConfig(stage=stage, data=list(data), out=out, preset=preset, init=init, steps=steps,
                              batch=batch, lr=lr, warmup=warmup, cooldown=cooldown, bf16=bf16, seed=seed,
                              variant=variant, init_dcae=init_dcae, dcae_transfer=dcae_transfer,
                              log_every=log_every, ckpt_every=ckpt_every, ckpt_minutes=ckpt_minutes,
                              adv_weight=adv_weight, colour_weight=colour_weight,
                              latent_stats_samples=latent_stats_samples, resume=resume, zero1=zero1,
                              embodiment=embodiment, latent_cache=latent_cache, lpips=lpips,
                              teachers=_teachers(teacher), workers=workers, keep_decoded=keep_decoded,
                              progress=progress)
            path = run(cfg)
        except TrainingStopped as e:
            typer.echo(str(e), err=True)
            raise typer.Exit(128 + e.signum) from None
        except (DatasetError, NoUsableSamples, UnknownNameError, FileNotFoundError, RuntimeError, ValueError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        typer.echo(f"checkpoint: {path}")
