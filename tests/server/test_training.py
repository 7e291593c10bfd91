"""geact_server.training: each phase's loss falls on a tiny dataset (debug preset), exact resume,
and the `train` CLI command on a local typer app."""

import json

import numpy as np
import pytest
import torch
import typer
from typer.testing import CliRunner

from geact_server.training import TrainConfig, Trainer
from geact_server.training.cli import register
from tests.fixtures.datasets import make_dataset

STEPS = 24


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("train") / "ds", episodes=1, length=58)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cache"))  # shared: same debug CoAE weights -> same key


def _cfg(ds, out, phase, **kw):
    base = dict(phase=phase, data=[str(ds)], out=str(out), preset="debug", steps=STEPS, batch=2, lr=2e-3,
                warmup=1, log_every=1, ckpt_every=1000, progress=False, keep_decoded=2, latent_stats_samples=4)
    base.update(kw)
    return TrainConfig(**base)


TERMS = {"coae": "mse", "svp": "raw_v", "idm": "loss", "cotrain": "idm"}


@pytest.mark.parametrize("phase", ["coae", "svp", "idm", "cotrain"])
def test_phase_loss_falls(ds, cache, tmp_path, phase):
    kw = dict(batch=1, steps=12, lr=5e-4) if phase == "coae" else dict(latent_cache=cache)
    if phase == "cotrain":
        kw.update(steps=12)
    tr = Trainer(_cfg(ds, tmp_path / phase, phase, **kw))
    recs = [tr.train_step() for _ in range(tr.cfg.steps)]
    term = [r[TERMS[phase]] for r in recs]
    assert all(np.isfinite(r["loss"]) and np.isfinite(r["grad_norm"]) for r in recs)
    factor = 0.95 if phase == "cotrain" else 0.8  # cotrain: the IDM term, 12 steps
    assert np.mean(term[-4:]) < factor * np.mean(term[:4]), term
    if phase == "cotrain":
        assert all(r["replay_exact"] == 1.0 and "energy_chosen" in r and "energy_spread" in r for r in recs)


@pytest.mark.parametrize("phase", ["idm", "coae", "svp", "cotrain"])
def test_resume_gives_same_next_step_loss(ds, cache, tmp_path, phase):
    kw = dict(steps=4, ckpt_every=2, lr=1e-3, warmup=3)
    kw.update(dict(batch=1) if phase == "coae" else dict(latent_cache=cache))
    full = Trainer(_cfg(ds, tmp_path / "full", phase, **kw))
    full.run()
    part = Trainer(_cfg(ds, tmp_path / "part", phase, **{**kw, "steps": 2}))
    part.run()
    resumed = Trainer(_cfg(ds, tmp_path / "part", phase, **kw, resume=True))
    assert resumed.step == 2
    resumed.run()

    def losses(d):
        return {r["step"]: r["loss"] for r in map(json.loads, (d / "log.jsonl").read_text().splitlines())
                if "loss" in r}

    a, b = losses(tmp_path / "full"), losses(tmp_path / "part")
    assert a[3] == b[3] and a[4] == b[4]  # bit-identical next steps
    st = json.loads((tmp_path / "part" / "latest.json").read_text())
    assert st["step"] == 4 and (tmp_path / "part" / st["path"] / "train_state.safetensors").is_file()


def test_checkpoint_carries_norm_and_latent_stats(ds, tmp_path):
    from geact_server.policy import Policy

    tr = Trainer(_cfg(ds, tmp_path / "c", "coae", steps=1, batch=1))
    path = tr.run()
    pol = Policy.from_checkpoint(path, components=("coae", "svp", "idm"))
    assert not torch.equal(pol.norm["aloha"].action_std, torch.ones(32))
    assert not torch.equal(pol.coae.latent_std, torch.ones_like(pol.coae.latent_std))


def test_workers_build_the_same_batches(ds, cache, tmp_path):
    """--workers N: data-loader processes prepare exactly the batches the training process would
    (a sample depends only on its key), in step order, also after a jump and past the end; a run
    stops them."""
    tr = Trainer(_cfg(ds, tmp_path / "w", "idm", steps=3, latent_cache=cache, workers=2))
    for step in (0, 1, 2, 0, 3):  # in order, a jump back (a new loader from that step), past the end
        tr.step = step
        pooled = tr.next_batch()
        tr.cfg.workers = 0
        plain = tr.next_batch()
        tr.cfg.workers = 2
        assert pooled.keys() == plain.keys() and pooled["instruction"] == plain["instruction"]
        assert all(torch.equal(pooled[k], plain[k]) for k in plain if k != "instruction"), step
    tr.step = 0
    tr.run()
    assert tr._loader is None  # the run stopped its data-loader processes
    log = [json.loads(x) for x in (tmp_path / "w" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3] and log[0]["config"]["workers"] == 2


def test_train_cli(ds, tmp_path):
    app = typer.Typer()
    register(app)

    @app.command()
    def other():  # a second command so typer keeps `train` as a subcommand
        pass

    runner = CliRunner()
    out = tmp_path / "cli"
    r = runner.invoke(app, ["train", "idm", "--preset", "debug", "--data", str(ds), "--out", str(out),
                            "--steps", "2", "--batch", "1", "--log-every", "1", "--no-progress"])
    assert r.exit_code == 0, r.output
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert log[0]["event"] == "start" and log[0]["phase"] == "idm"  # the training phase (wire hops are stages)
    assert {"loss", "lr", "grad_norm", "samples_per_s"} <= set(log[-1])
    bad = make_dataset(tmp_path / "bad", episodes=1, length=58)
    (bad / "meta" / "info.json").write_text("{not json")
    r = runner.invoke(app, ["train", "svp", "--preset", "debug", "--data", str(bad), "--out", str(tmp_path / "o2")])
    assert r.exit_code == 2 and "info.json" in r.output and not (tmp_path / "o2").exists()


def test_sigterm_saves_then_resume_continues(ds, cache, tmp_path):
    """A kill between checkpoints loses nothing: the step in flight finishes, a checkpoint is
    written, TrainingStopped names --resume, and the resumed run ends where an unbroken one does."""
    import os
    import signal

    from geact_server.training.loop import TrainingStopped

    cfg = _cfg(ds, tmp_path / "run", "idm", steps=6, ckpt_every=1000, ckpt_minutes=0, latent_cache=cache)
    tr = Trainer(cfg)
    step = tr.train_step

    def killed_after_two():
        rec = step()
        if tr.step == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return rec

    tr.train_step = killed_after_two
    with pytest.raises(TrainingStopped, match="--resume") as e:
        tr.run()
    assert e.value.step == 2 and e.value.signum == signal.SIGTERM
    assert json.loads((tmp_path / "run" / "latest.json").read_text())["step"] == 2
    assert signal.getsignal(signal.SIGTERM) is not tr  # handlers restored
    events = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert {"event": "stopped", "signal": "SIGTERM", "step": 2} in events
    resumed = Trainer(_cfg(ds, tmp_path / "run", "idm", steps=6, ckpt_every=1000, ckpt_minutes=0,
                           latent_cache=cache, resume=True))
    assert resumed.step == 2
    resumed.run()
    assert json.loads((tmp_path / "run" / "latest.json").read_text())["step"] == 6


def test_checkpoints_also_come_on_wall_time(ds, cache, tmp_path, monkeypatch):
    """ckpt_minutes: a checkpoint every M minutes even when ckpt_every steps are far off."""
    import geact_server.training.loop as loop

    clock = iter(range(0, 10_000, 100))  # each monotonic() call: +100 s
    monkeypatch.setattr(loop.time, "monotonic", lambda: float(next(clock)))
    cfg = _cfg(ds, tmp_path / "run", "idm", steps=3, ckpt_every=1000, ckpt_minutes=1.0, latent_cache=cache,
               keep_checkpoints=10)
    Trainer(cfg).run()
    saved = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("step-*"))
    assert saved == ["step-0000001", "step-0000002", "step-0000003"]


def test_latent_cache_build_resumes_and_reports(ds, tmp_path):
    from geact_server.data import LatentCache, open_sources
    from geact_server.policy import Policy

    policy = Policy.from_preset("debug", components=("coae",))
    src = open_sources([str(ds)])
    cache = LatentCache(tmp_path / "c", policy.coae, src)
    calls = []
    cache.build(progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 1)] and cache.is_complete()
    ep = next(cache.dir.glob("*/ep*.safetensors"))
    before = ep.stat().st_mtime_ns
    (cache.dir / "meta.json").unlink()  # as if killed before the end: whole episode files are kept
    again = LatentCache(tmp_path / "c", policy.coae, src)
    again.build()
    assert ep.stat().st_mtime_ns == before and again.is_complete()
    assert not list(cache.dir.glob("*/*.tmp"))
