"""2-process gloo DDP on CPU: gradients equal a single process on the same global batch
(svp: the MeanFlow JVP pass runs on the unwrapped SVP inside the DDP-wrapped loss module; idm),
and a ZeRO-1 step equals plain AdamW.

Both compare after a few optimizer steps: every model zero-inits its output layers (docs/design.md
section 5), so at step 0 only 2 of the IDM's 64 parameter tensors (4 of the SVP's 121) have a
non-zero gradient, and an equality over the rest would compare zeros with zeros. Each test also
asserts that most tensors carry a difference larger than its tolerance, so it can fail."""

import datetime
import os
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from services.launcher import free_port
from tests.fixtures.datasets import make_dataset

STEPS = 3  # optimizer steps before the comparison: the zero-init layers have moved (step 1 moves them)
# Each tensor is compared as a change from a reference (zero for a gradient, init for a parameter),
# within RTOL of its largest change: measured, DDP gradients agree to 4e-6 of that and ZeRO-1 updates
# to 2e-4; a gradient left un-averaged or a shard not broadcast is off by ~1.
RTOL = 1e-3
# A tensor counts as compared only if it changed by more than MOVED: the smallest IDM gradient after
# STEPS is ~2.5e-6, an Adam step moves a parameter by ~lr = 1e-3, weight decay alone by ~3e-8; one SVP
# tensor's gradient is float noise (~3e-11), held to RTOL * MOVED.
MOVED = 1e-6
SHARE = 0.9  # at least this fraction of the tensors must count


def _run_two_ranks(target, *args) -> None:
    """Spawn ranks 0 and 1 of a gloo group running target(rank, 2, port, *args); bounded in time."""
    ctx = mp.get_context("spawn")
    port = free_port()
    procs = [ctx.Process(target=target, args=(r, 2, port, *args)) for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=240)
    for p in procs:
        if p.is_alive():
            p.kill()
    assert all(p.exitcode == 0 for p in procs), [p.exitcode for p in procs]


def _in_group(rank: int, world: int, port: int, fn, out: str) -> None:
    """Run fn() as `rank` of a gloo group and save what it returns as <out>/rank<r>.safetensors."""
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=120))
    try:
        save_file(fn(), str(Path(out) / f"rank{rank}.safetensors"))
    finally:
        dist.destroy_process_group()


def _trainer(phase: str, ds: str, out: str, batch: int, zero1: bool = False):
    from geact_server.training import TrainConfig, Trainer

    # lr 1e-3 at full rate from step 1: the parameters move well past the comparison's tolerance
    return Trainer(TrainConfig(phase=phase, data=[ds], out=out, preset="debug", steps=STEPS + 1, batch=batch,
                               lr=1e-3, warmup=1, progress=False, keep_decoded=1, zero1=zero1))


def _params(tr) -> list[torch.nn.Parameter]:
    return [p for ps in tr.param_groups.values() for p in ps]


def _grads_after_steps(phase: str, ds: str, out: str, batch: int) -> dict[str, torch.Tensor]:
    """The gradients of step STEPS + 1, after STEPS optimizer steps (an unused parameter: zeros)."""
    tr = _trainer(phase, ds, out, batch)
    for _ in range(STEPS):
        tr.train_step()
    tr.compute_grads(tr.next_batch())
    return {str(i): (p.grad if p.grad is not None else torch.zeros_like(p)).detach().clone()
            for i, p in enumerate(_params(tr))}


def _assert_equal_and_meaningful(got: dict, want: dict, reference: dict, what: str) -> None:
    """got - reference == want - reference tensor by tensor (within RTOL of the tensor's largest
    change), and >= SHARE of the tensors changed by more than MOVED (else the equality would hold
    for a run that did nothing)."""
    assert set(got) == set(want)
    scale = {k: (want[k] - reference[k]).abs().max().item() for k in want}
    moved = [k for k in want if scale[k] > MOVED]
    assert len(moved) >= SHARE * len(want), f"only {len(moved)} of {len(want)} {what} changed by more than {MOVED}"
    err = {k: (got[k] - want[k]).abs().max().item() for k in want}
    tol = {k: RTOL * max(scale[k], MOVED) for k in want}  # a tensor that did not count: float noise of ~0
    bad = sorted((k for k in want if err[k] > tol[k]), key=lambda k: -err[k] / tol[k])
    assert not bad, f"{len(bad)} of {len(want)} {what} differ, e.g. tensor {bad[0]}: max |diff| {err[bad[0]]:.3g} " \
                    f"for changes up to {scale[bad[0]]:.3g}"


def _ddp_rank(rank: int, world: int, port: int, phase: str, ds: str, out: str) -> None:
    _in_group(rank, world, port, lambda: _grads_after_steps(phase, ds, out, batch=1), out)


@pytest.mark.parametrize("phase", ["idm", pytest.param("svp", marks=pytest.mark.slow)])
def test_ddp_grads_equal_single_process(phase, tmp_path):
    ds = str(make_dataset(tmp_path / "ds", episodes=1, length=58))
    single = _grads_after_steps(phase, ds, str(tmp_path / "single"), batch=2)
    _run_two_ranks(_ddp_rank, phase, ds, str(tmp_path))
    zeros = {k: torch.zeros_like(v) for k, v in single.items()}
    for rank in (0, 1):  # all-reduced: both ranks hold the global batch's gradient
        ddp = load_file(str(tmp_path / f"rank{rank}.safetensors"))
        _assert_equal_and_meaningful(ddp, single, zeros, f"rank {rank}'s gradients")


def _stepped(ds: str, out: str, batch: int, zero1: bool) -> tuple[dict, dict]:
    """Parameters at init and after STEPS optimizer steps (AdamW, or ZeRO-1 sharded AdamW under DDP)."""
    tr = _trainer("idm", ds, out, batch, zero1=zero1)
    assert tr.zero1 == zero1, "ZeRO-1 is on exactly under a 2-process group with zero1=True"
    init = {str(i): p.detach().clone() for i, p in enumerate(_params(tr))}
    for _ in range(STEPS):
        tr.train_step()
    return init, {str(i): p.detach().clone() for i, p in enumerate(_params(tr))}


def _zero1_rank(rank: int, world: int, port: int, ds: str, out: str) -> None:
    _in_group(rank, world, port, lambda: _stepped(ds, out, batch=1, zero1=True)[1], out)


# ~12 s: in make test-slow, which CI runs right after make test (kept under CI's 15 minutes);
# test_ddp_grads_equal_single_process[idm] keeps a DDP check in make test.
@pytest.mark.slow
def test_zero1_steps_equal_single_process_adamw(tmp_path):
    """ZeRO-1 shards AdamW's state across ranks, each rank steps its shard and broadcasts it; the
    parameters of both ranks must equal plain AdamW steps of one process on the same global batch."""
    ds = str(make_dataset(tmp_path / "ds", episodes=1, length=58))
    init, single = _stepped(ds, str(tmp_path / "single"), batch=2, zero1=False)
    _run_two_ranks(_zero1_rank, ds, str(tmp_path))
    for rank in (0, 1):
        sharded = load_file(str(tmp_path / f"rank{rank}.safetensors"))
        _assert_equal_and_meaningful(sharded, single, init, f"rank {rank}'s parameters")
