"""The learning rate the trainer really steps with, read off the optimizer as each step runs and
from log.jsonl: warmup, constant, then the final cooldown to zero (App. B.3, docs/training.md
"Paper fidelity"). tests/server/test_fidelity.py checks lr_at and TrainConfig's cooldown alone."""

import json

import pytest

from geact_server.training import TrainConfig, Trainer
from tests.fixtures.datasets import make_dataset

BASE, WARMUP, STEPS, COOLDOWN = 1e-3, 2, 8, 4


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("lr") / "ds", episodes=1, length=58)


def _applied_rates(tr: Trainer) -> list[float]:
    """Record each optimizer's rate as its step() runs (every param group: one rate)."""
    seen = []
    for opt in tr.optimizers.values():
        step = opt.step

        def recorded(*a, _opt=opt, _step=step, **kw):
            rates = {g["lr"] for g in _opt.param_groups}
            assert len(rates) == 1, rates
            seen.append(rates.pop())
            return _step(*a, **kw)

        opt.step = recorded
    return seen


def test_run_applies_warmup_then_cooldown_to_zero(ds, tmp_path):
    cfg = TrainConfig(phase="idm", data=[str(ds)], out=str(tmp_path / "run"), preset="debug", steps=STEPS, batch=1,
                      lr=BASE, warmup=WARMUP, cooldown=COOLDOWN, log_every=1, ckpt_every=1000, ckpt_minutes=0,
                      progress=False, latent_cache=str(tmp_path / "cache"))
    tr = Trainer(cfg)
    applied = _applied_rates(tr)
    tr.run()
    logged = [r["lr"] for r in map(json.loads, (tmp_path / "run" / "log.jsonl").read_text().splitlines()) if "lr" in r]
    assert applied == pytest.approx(logged, rel=1e-12) and len(applied) == STEPS
    # written out, not from lr_at: warmup 1/2, 2/2; constant; then 4/4 .. 1/4 of the base rate
    cooldown = [BASE * k / COOLDOWN for k in range(COOLDOWN, 0, -1)]
    want = [BASE / 2, BASE] + [BASE] * (STEPS - WARMUP - COOLDOWN) + cooldown
    assert applied == pytest.approx(want, rel=1e-9)
    # linear to zero: one more drop of the same size, a step after the run's last, reaches 0
    assert applied[-1] - (applied[-2] - applied[-1]) == pytest.approx(0, abs=1e-12)

