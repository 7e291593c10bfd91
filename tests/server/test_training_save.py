"""A checkpoint save that dies midway (disk full, a kill) leaves the previous checkpoint and
<out>/latest.json intact and loadable, no half-written checkpoint among the checkpoints, and a
resume that goes on from the previous one."""

import json

import pytest

import geact_server.checkpoint as checkpoint
import geact_server.training.state as state
from geact_server.checkpoint import latest_checkpoint, read_checkpoint
from geact_server.policy import Policy
from geact_server.training import TrainConfig, Trainer
from geact_server.training.state import load_train_state
from tests.fixtures.datasets import make_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("save") / "ds", episodes=1, length=58)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cache"))


def _cfg(ds, cache, out, **kw):
    base = dict(phase="idm", data=[str(ds)], out=str(out), preset="debug", steps=4, batch=1, lr=1e-3, warmup=1,
                ckpt_every=2, ckpt_minutes=0, keep_checkpoints=1, progress=False, latent_cache=cache)
    return TrainConfig(**{**base, **kw})


class DiskFull(OSError):
    pass


def _writers_fail_after(monkeypatch, n: int) -> None:
    """Every safetensors file a checkpoint writes (policy components, training state) goes through
    one counter: the first n are written, the next raises, as a full disk would."""
    calls = []

    def wrap(real):
        def save_file(tensors, filename, metadata=None):
            if len(calls) >= n:
                raise DiskFull(f"no space left writing {filename}")
            calls.append(filename)
            return real(tensors, filename, metadata=metadata)
        return save_file

    monkeypatch.setattr(checkpoint, "save_file", wrap(checkpoint.save_file))
    monkeypatch.setattr(state, "save_file", wrap(state.save_file))


def _assert_loadable(run, step: int) -> None:
    latest = json.loads((run / "latest.json").read_text())
    assert latest["step"] == step
    d = latest_checkpoint(run)
    read_checkpoint(d, verify=True)  # every file there, every hash right
    assert load_train_state(d)[0]["step"] == step
    Policy.from_checkpoint(run, components=("coae", "svp", "idm"))


# 1: after the first file (a component half-saved); 4: every component saved, the training state not
@pytest.mark.parametrize("written", [1, 4])
def test_interrupted_save_keeps_the_previous_checkpoint(ds, cache, tmp_path, monkeypatch, written):
    run = tmp_path / "run"
    Trainer(_cfg(ds, cache, run, steps=2)).run()
    _assert_loadable(run, 2)
    with monkeypatch.context() as m:
        _writers_fail_after(m, written)
        with pytest.raises(DiskFull):
            Trainer(_cfg(ds, cache, run, resume=True)).run()  # dies saving step 4
    _assert_loadable(run, 2)
    assert [p.name for p in (run / "checkpoints").glob("step-*")] == ["step-0000002"]
    # The resumed run saves step 3 with keep_checkpoints=1: the half-written step 4 must not count
    # as the newest checkpoint (and get step 3 pruned from under latest.json).
    killed = run / "checkpoints" / ".step-0000004.partial"  # what a save killed with SIGKILL leaves
    killed.mkdir()
    (killed / "coae.safetensors").write_bytes(b"half")
    resumed = Trainer(_cfg(ds, cache, run, steps=3, ckpt_every=1, resume=True))
    assert resumed.step == 2
    resumed.run()
    _assert_loadable(run, 3)
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["step-0000003"]  # nothing half-written left
