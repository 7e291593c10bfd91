"""recipes.proxies on a tiny held-out dataset and a random `debug` checkpoint: every figure is
there, finite, and its baselines mean what they say (the copy baseline and the hold baseline are
computed from the data alone, so they can be checked by hand)."""

from __future__ import annotations

import math

import torch

from geact_server.policy import Policy
from recipes.proxies import proxies
from tests.fixtures.datasets import make_dataset


def test_proxies_report_every_figure(tmp_path):
    # 200 frames: samples (which need 78 frames of future) fall in both instruction segments
    data = make_dataset(tmp_path / "heldout", episodes=2, length=200, size=(256, 384))
    ckpt = Policy.from_preset("debug").save(tmp_path / "ckpt")
    out = proxies(str(ckpt), [str(data)], every=20, batch=4)
    assert out["samples"] >= 2 and out["episodes"] == 2
    # two instructions in the data: the wrong-instruction plan is measured too
    assert set(out["latent_mse"]) == {"planned", "planned_wrong_instruction", "copy"}
    for name in ("recorded", "planned", "zeros", "hold"):
        figs = out[f"action_mae_{name}"]
        assert math.isfinite(figs["arm"]) and math.isfinite(figs["gripper"]) and len(figs["arm_by_step"]) == 4
    assert all(math.isfinite(v) and v >= 0 for v in out["latent_mse"].values())
    # the dataset's actions are state + 0.05 on every joint, so holding the state misses by
    # ~0.05 plus how far the state moves over the executed steps (identity-free check: > 0)
    assert out["action_mae_hold"]["arm"] > 0.04


def test_one_instruction_skips_the_wrong_instruction_figure(tmp_path):
    """Regression: with a single instruction in the samples there is nothing to swap it for
    (this raised StopIteration)."""
    data = make_dataset(tmp_path / "heldout", episodes=1, length=120, size=(256, 384))
    ckpt = Policy.from_preset("debug").save(tmp_path / "ckpt")
    out = proxies(str(ckpt), [str(data)], every=40)
    assert "planned_wrong_instruction" not in out["latent_mse"] and "copy" in out["latent_mse"]


def test_noise_scale_zero_is_deterministic(tmp_path):
    data = make_dataset(tmp_path / "heldout", episodes=1, length=120, size=(256, 384))
    ckpt = Policy.from_preset("debug").save(tmp_path / "ckpt")
    torch.manual_seed(0)
    a = proxies(str(ckpt), [str(data)], every=60, noise_scale=0.0, seed=3)
    b = proxies(str(ckpt), [str(data)], every=60, noise_scale=0.0, seed=3)
    assert a["action_mae_recorded"] == b["action_mae_recorded"]
