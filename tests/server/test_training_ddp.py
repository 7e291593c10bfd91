"""2-process gloo DDP on CPU: gradients equal a single process on the same global batch
(svp: the MeanFlow JVP pass runs on the unwrapped SVP inside the DDP-wrapped loss module; idm)."""

import os
import tempfile
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from services.launcher import free_port
from tests.fixtures.datasets import make_dataset


def _run_two_ranks(target, *args) -> None:
    """Spawn ranks 0 and 1 of a gloo group running target(rank, 2, port, *args); bounded in time."""
    ctx = mp.get_context("spawn")
    port = free_port()
    procs = [ctx.Process(target=target, args=(r, 2, port, *args)) for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=150)
    for p in procs:
        if p.is_alive():
            p.kill()
    assert all(p.exitcode == 0 for p in procs), [p.exitcode for p in procs]


def _grads(phase: str, ds: str, out: str, batch: int):
    from geact_server.training import TrainConfig, Trainer

    tr = Trainer(TrainConfig(phase=phase, data=[ds], out=out, preset="debug", steps=2, batch=batch, progress=False,
                             keep_decoded=1))
    tr.compute_grads(tr.next_batch())
    params = [p for ps in tr.param_groups.values() for p in ps]
    return {str(i): (p.grad if p.grad is not None else torch.zeros_like(p)).detach().clone()
            for i, p in enumerate(params)}


def _worker(rank: int, world: int, port: int, phase: str, ds: str, out: str):
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=__import__("datetime").timedelta(seconds=60))
    try:
        g = _grads(phase, ds, out, batch=1)
        if rank == 0:
            save_file(g, str(Path(out) / "ddp_grads.safetensors"))
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("phase", ["idm", pytest.param("svp", marks=pytest.mark.slow)])
def test_ddp_grads_equal_single_process(phase, tmp_path):
    ds = str(make_dataset(tmp_path / "ds", episodes=1, length=58))
    single = _grads(phase, ds, str(tmp_path / "single"), batch=2)
    _run_two_ranks(_worker, phase, ds, str(tmp_path))
    ddp = load_file(str(tmp_path / "ddp_grads.safetensors"))
    assert set(ddp) == set(single)
    for k in single:
        assert torch.allclose(ddp[k], single[k], atol=1e-6, rtol=1e-4), k


def _stepped(ds: str, out: str, batch: int, zero1: bool):
    """Parameters after one optimizer step (AdamW, or ZeRO-1 sharded AdamW under DDP)."""
    from geact_server.training import TrainConfig, Trainer

    tr = Trainer(TrainConfig(phase="idm", data=[ds], out=out, preset="debug", steps=2, batch=batch, progress=False,
                             keep_decoded=1, zero1=zero1))
    tr.train_step()
    params = [p for ps in tr.param_groups.values() for p in ps]
    return {str(i): p.detach().clone() for i, p in enumerate(params)}, tr.zero1


def _zero1_worker(rank: int, world: int, port: int, ds: str, out: str):
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=__import__("datetime").timedelta(seconds=60))
    try:
        params, sharded = _stepped(ds, out, batch=1, zero1=True)
        assert sharded, "ZeRO-1 was not enabled under a 2-process group"
        if rank == 0:
            save_file(params, str(Path(out) / "zero1_params.safetensors"))
    finally:
        dist.destroy_process_group()


def test_zero1_step_equals_single_process_adamw(tmp_path):
    """ZeRO-1 shards AdamW's state across ranks; the updated parameters must equal a plain AdamW
    step of one process on the same global batch."""
    ds = str(make_dataset(tmp_path / "ds", episodes=1, length=58))
    single, _ = _stepped(ds, str(tmp_path / "single"), batch=2, zero1=False)
    _run_two_ranks(_zero1_worker, ds, str(tmp_path))
    sharded = load_file(str(tmp_path / "zero1_params.safetensors"))
    assert set(sharded) == set(single)
    for k in single:
        assert torch.allclose(sharded[k], single[k], atol=1e-6, rtol=1e-5), k
