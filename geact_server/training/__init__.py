"""Training phases (App. B): `coae`, `svp`, `idm`, `cotrain` (KASO, Algorithm 1).

    optim.py   AdamW (0.9, 0.95), wd 1e-5, clip 1.0, warmup (+ SVP linear decay), ZeRO-1
    phases.py  one class per phase: loss terms and backward (DDP-safe MeanFlow JVP)
    state.py   training state in safetensors + JSON (never pickle)
    loop.py    Trainer: log.jsonl, progress bar, checkpoints, exact resume, torchrun
    cli.py     `geact train ...` (register(app))
"""

from geact_server.training.loop import PHASE_DEFAULTS, TrainConfig, Trainer, train

__all__ = ["PHASE_DEFAULTS", "TrainConfig", "Trainer", "train"]
