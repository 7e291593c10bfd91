"""recipes.oracle: the cloned simulator's future is the future the real one reaches; the oracle-future
and model policies run whole episodes on a random `debug` checkpoint; DAgger samples written by the
harness train the IDM through `geact train idm --samples`, standardized exactly as demonstrations are."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from geact_server.data.cache import coae_hash
from geact_server.data.latent_samples import LatentSamples, SampleWriter
from geact_server.policy import Policy
from geact_server.schedule import ScheduleConfig
from recipes import oracle
from robot_client.experts.replan import replan_pick
from robot_client.sim.env import VIEWS, SimEnv
from robot_client.tasks import get_task


@pytest.fixture(scope="module")
def debug_ckpt(tmp_path_factory):
    return str(Policy.from_preset("debug").save(tmp_path_factory.mktemp("ckpt") / "debug"))


def test_true_future_is_what_the_real_sim_then_renders():
    """The clone copies the whole physics state: stepping the real env with the same rows renders
    the same pixels at the eq. 6 frames (a clone that missed qvel or the warm start would drift)."""
    ep = get_task("pick-red-cube-left").episode(3)
    env, clone = SimEnv(ep.scene), SimEnv(ep.scene)
    try:
        for _ in range(7):  # leave the start pose, so velocities are non-zero
            env.step(env.last_action + 0.02)
        traj = replan_pick(env, ep.goal, {})
        frames, want, clip = oracle.true_future(env, clone, traj, ScheduleConfig())
        assert want[:4] == [13, 26, 39, 52] and want[-1] == clip and len(want) == 6
        assert env.steps == 7, "the real env must not move"
        real = {v: [] for v in VIEWS}
        for k in range(1, want[-1] + 1):
            env.step(traj[min(k - 1, len(traj) - 1)])
            if k in want:
                for v, img in env.render().items():
                    real[v].append(img)
        for v in VIEWS:
            assert frames[v].shape == (6, 256, 384, 3)
            np.testing.assert_array_equal(frames[v], np.stack(real[v]))
    finally:
        env.close()
        clone.close()


def test_expert_rows_pad_by_holding_the_last_row():
    traj = np.arange(60 * 14, dtype=np.float32).reshape(60, 14)
    dense, sparse = oracle.expert_rows(traj, [70, 100])
    assert dense.shape == (52, 14) and np.array_equal(dense, traj[:52])
    assert np.array_equal(sparse, traj[[59, 59]])


@pytest.mark.parametrize("kind", ["oracle-future", "model"])
def test_policies_run_an_episode_and_write_dagger_samples(tmp_path, debug_ckpt, kind):
    model = Policy.from_checkpoint(debug_ckpt)
    writer = SampleWriter(tmp_path / "dagger", "aloha", coae_hash(model.coae))
    res = oracle.run_episode(kind, "pick-red-cube-left", 1_000_000, model, dagger=writer, max_steps=60)
    assert res.error is None and res.calls >= 1
    info = writer.close()
    assert info["samples"] == res.calls and info["shards"] == 1
    meta = json.loads((tmp_path / "dagger" / "meta.json").read_text())
    assert meta["coae_sha256"] == coae_hash(model.coae)
    ds = LatentSamples([tmp_path / "dagger"], model.norm, model.cfg.embodiments, coae_hash(model.coae))
    s = ds[(0, 0)]
    cfg = model.cfg
    assert s["latents"].shape == (cfg.idm.views, cfg.idm.frames, cfg.idm.tokens_per_frame, cfg.idm.latent_channels)
    assert s["actions"].shape == (54, 32) and s["frame_index"].tolist()[:5] == [0, 13, 26, 39, 52]


def test_gate_refuses_training_seeds_and_dagger_refuses_held_out_ones(tmp_path, debug_ckpt):
    with pytest.raises(ValueError, match="--seed"):
        oracle.run_suite("oracle-future", debug_ckpt, episodes=1, seed=1_000_000)
    with pytest.raises(ValueError, match="--seed"):
        oracle.run_suite("oracle-future", debug_ckpt, episodes=1, seed=0, dagger=str(tmp_path / "d"))
    with pytest.raises(ValueError, match="--checkpoint"):
        oracle.run_suite("model", None)


def test_latent_samples_standardize_like_demonstrations(tmp_path, debug_ckpt):
    """Delta actions: the offset origin is the sample's own state, so an expert that holds still
    gives zero arm offsets before standardization (what TrainingData does for a demonstration)."""
    model = Policy.from_checkpoint(debug_ckpt)
    norm = model.norm["aloha"]
    norm.delta_mask[:6] = 1.0
    w = SampleWriter(tmp_path / "s", "aloha", "abc")
    cfg = model.cfg.idm
    state = np.linspace(-0.5, 0.5, 14).astype(np.float32)
    z = torch.randn(cfg.views, 1, cfg.tokens_per_frame, cfg.latent_channels)
    w.add(z, torch.randn(cfg.views, 6, cfg.tokens_per_frame, cfg.latent_channels), state,
          np.tile(state, (52, 1)), np.tile(state, (2, 1)), [0, 13, 26, 39, 52, 70, 100])
    w.end_episode("x")
    s = LatentSamples([tmp_path / "s"], model.norm, model.cfg.embodiments, "abc")[(0, 5)]
    expect = (torch.from_numpy(state[:6]) * 0 - norm.action_mean[:6]) / norm.action_std[:6]
    assert torch.allclose(s["actions"][:, :6], expect.expand(54, 6), atol=1e-6)
    assert torch.allclose(s["latents"][:, :1], z.half().float())
    with pytest.raises(ValueError, match="CoAE"):
        LatentSamples([tmp_path / "s"], model.norm, model.cfg.embodiments, "other")
    with pytest.raises(ValueError, match="use another folder"):
        SampleWriter(tmp_path / "s", "aloha", "other")


def test_train_idm_on_demonstrations_plus_samples(tmp_path, debug_ckpt):
    from geact_server.training import TrainConfig
    from geact_server.training.loop import Trainer
    from tests.fixtures.datasets import make_dataset

    data = make_dataset(tmp_path / "data", episodes=1, length=90, size=(256, 384))
    model = Policy.from_checkpoint(debug_ckpt)
    writer = SampleWriter(tmp_path / "dagger", "aloha", coae_hash(model.coae))
    oracle.run_episode("oracle-future", "pick-red-cube-left", 1_000_000, model, dagger=writer, max_steps=60)
    n_extra = writer.close()["samples"]
    cfg = TrainConfig(phase="idm", data=[str(data)], out=str(tmp_path / "run"), init=debug_ckpt, steps=2, batch=2,
                      samples=[str(tmp_path / "dagger")], latent_cache=str(tmp_path / "cache"), progress=False)
    tr = Trainer(cfg)
    demos = len(tr.data.parts[0])
    repeat = len(tr.data.parts) - 1  # samples_share 0.5: about as many draws as the demonstrations
    assert len(tr.data) == demos + repeat * n_extra and abs(repeat * n_extra - demos) <= n_extra
    rows = [tr.data[(len(tr.data) - 1, 0)], tr.data[(0, 0)]]
    assert set(rows[0]) >= {"latents", "actions", "state", "dim_mask", "embodiment", "seed"}
    assert rows[0]["latents"].shape == rows[1]["latents"].shape
    tr.run()
    assert (tmp_path / "run" / "latest.json").is_file()


@pytest.mark.parametrize("kind", ["expert", "oracle-future"])
def test_a_gate_writes_the_eval_report(tmp_path, debug_ckpt, kind):
    from robot_client.eval import report

    doc = oracle.run_suite(kind, debug_ckpt if kind != "expert" else None, episodes=1,
                           tasks=("pick-red-cube-left",), max_steps=60)
    assert doc["transport"] == "in-process" and doc["policy"] == kind and doc["tasks"][0]["n"] == 1
    paths = report.write(doc, tmp_path / "out")
    md = paths[1].read_text()
    assert "pick-red-cube-left" in md and (kind in md or "replan-expert" in md)
    assert json.loads(paths[0].read_text())["schema"] == report.SCHEMA


def test_execute_n_sets_how_many_rows_run_between_calls():
    """--execute-n: the expert through the chunk loop calls twice as often at 15 rows as at 30."""
    calls = {}
    for n in (15, 30):
        doc = oracle.run_suite("expert", None, episodes=1, tasks=("pick-red-cube-left",), max_steps=60, execute_n=n)
        assert doc["execute_n"] == n
        calls[n] = doc["tasks"][0]["calls"]
    assert calls[15] == 2 * calls[30] == 4
