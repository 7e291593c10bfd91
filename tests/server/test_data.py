"""geact_server.data: eq. 6 sample construction, clip-end handling, standardization stats,
phase filtering, dataset errors before training, resumable sampler, latent-cache invalidation."""


import numpy as np
import pytest
import torch

from geact_proto import get_embodiment
from geact_proto.dataset import DatasetError, Segment

from geact_server.data import (
    LatentCache,
    NoUsableSamples,
    ResumableSampler,
    SampleConfig,
    TrainingData,
    clip_end,
    compute_norm_stats,
    open_sources,
    sample_indices,
)
from geact_server.data.dataset import resize_frames
from geact_server.data.stats import ACTION_STD_FLOOR, CONSTANT_ACTION_STD, STATE_STD_FLOOR
from geact_server.presets import get_preset
from geact_server.schedule import ScheduleConfig
from tests.fixtures.datasets import make_dataset

SPEC = get_embodiment("aloha")
SCHED = ScheduleConfig()




@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "ds")


def test_clip_end_and_eq6_indices():
    segs = [Segment(0, 120, "a"), Segment(120, 200, "b")]
    no_jit = SampleConfig(jitter=0, p_extend=0.0)
    rng = np.random.default_rng(0)
    t = clip_end(10, 200, segs, 0, rng, no_jit, SCHED)
    assert t == 119 - 10  # clip end = last frame of the segment
    idx = sample_indices(10, t, SCHED)
    assert idx["frames"] == [10, 23, 36, 49, 62, 91, 119]  # eq. 6: f0, 4 dense, 2 sparse ending at f0 + T
    assert idx["dense_actions"] == list(range(10, 62)) and idx["sparse_actions"] == [91, 119]
    # extension to the end of the following segment, clamped inside the episode
    assert clip_end(10, 200, segs, 0, rng, SampleConfig(jitter=0, p_extend=1.0), SCHED) == 189
    # near the segment end the clip is lengthened to H + N_s so the sparse frames stay distinct
    assert clip_end(100, 200, segs, 0, rng, no_jit, SCHED) == 54
    # no instruction: default clip; jitter stays within +-jitter
    assert clip_end(0, 200, [], None, rng, no_jit, SCHED) == 90
    ts = {clip_end(10, 200, segs, 0, np.random.default_rng(s), SampleConfig(jitter=3, p_extend=0.0), SCHED)
          for s in range(50)}
    assert ts <= set(range(106, 113)) and len(ts) > 3
    # clamp at the episode end
    assert clip_end(20, 80, [Segment(0, 80, "a")], 0, rng, SampleConfig(jitter=3, p_extend=0.0), SCHED) <= 59


def test_std_floors_keep_low_variance_joints_sane():
    from geact_server.data.stats import _mean_std

    a = np.zeros((100, 3))
    a[:, 1] = np.linspace(0, 1e-3, 100)  # barely moves: std floored
    a[:, 2] = np.linspace(-1, 1, 100)  # moves: its own std
    mean, std = _mean_std([a], 3, ACTION_STD_FLOOR, CONSTANT_ACTION_STD)
    assert std[0] == CONSTANT_ACTION_STD and std[1] == ACTION_STD_FLOOR
    assert abs(float(std[2]) - a[:, 2].std()) < 1e-6 and (std[3:] == 1).all()


def test_sample_frames_actions_and_stats(ds):
    cfg = get_preset("debug")
    src = open_sources([ds])
    norm = compute_norm_stats(src)
    d = src[0].ds
    acts = np.concatenate([d.action(e) for e in range(len(d))]).astype(np.float64)
    st = norm["aloha"]
    assert np.allclose(st.action_mean[:14].numpy(), acts.mean(0), atol=1e-5)
    assert np.allclose(st.action_std[:13].numpy(), np.maximum(acts.std(0)[:13], ACTION_STD_FLOOR), atol=1e-5)
    # a constant joint is held exactly: whatever the model outputs moves it by at most 1e-4 per unit,
    # and its state is scaled by the floor (sensor noise must not become a huge normalized input)
    assert st.action_std[13] == CONSTANT_ACTION_STD and st.state_std[13] == STATE_STD_FLOOR
    out = st.denormalize_actions(torch.full((32,), 3.0))
    assert abs(float(out[13] - st.action_mean[13])) <= 3e-4
    assert (st.action_mean[14:] == 0).all() and (st.action_std[14:] == 1).all()  # padding
    data = TrainingData(src, "cotrain", cfg.schedule, norm, cfg.embodiments, seed=3,
                        cfg=SampleConfig(jitter=0, p_extend=0.0))
    row = int(np.nonzero((data.index[:, 2] == 5) & (data.index[:, 1] == 1))[0][0])
    s, p = data[(row, 7)], data.indices(row, 7)
    assert p["frames"] == [5, 18, 31, 44, 57, 58, 59] and p["instruction"] == "pick the cube"
    assert s["frames"].shape == (3, 7, 256, 384, 3) and s["instruction"] == "pick the cube"
    for vi, view in enumerate(SPEC.views):  # embodiment view order, resized to 256x384
        assert torch.equal(s["frames"][vi], resize_frames(d.frames(1, view, p["frames"])))
    rows = p["dense_actions"] + p["sparse_actions"]
    expect = (torch.from_numpy(d.action(1)[rows]) - st.action_mean[:14]) / st.action_std[:14]
    assert s["actions"].shape == (54, 32) and torch.allclose(s["actions"][:, :14], expect)
    assert (s["actions"][:, 14:] == 0).all() and s["dim_mask"].sum() == 14
    assert torch.allclose(s["state"][:14], (torch.from_numpy(d.state(1)[5]) - st.state_mean[:14]) / st.state_std[:14])


def test_delta_actions_are_offsets_from_the_start_state_on_arm_joints_only(ds, tmp_path):
    """action_frame delta-joints: the sample holds a - s(f0) on arm joints, grippers absolute; the
    stats describe those offsets, de-normalizing with the start state gives the recorded actions
    back, and a checkpoint round trip keeps the mask (an old one without it reads as absolute)."""
    from geact_server.normalization import NormStats, arm_joint_mask

    cfg = get_preset("debug")
    src = open_sources([ds])
    norm = compute_norm_stats(src, "delta-joints", cfg.schedule.horizon)
    st = norm["aloha"]
    grip = [i for i, n in enumerate(SPEC.joint_names) if "gripper" in n]
    assert st.is_delta and all(st.delta_mask[i] == 0 for i in grip) and st.delta_mask[:14].sum() == 14 - len(grip)
    assert torch.equal(st.delta_mask, arm_joint_mask("aloha")) and (st.delta_mask[14:] == 0).all()
    data = TrainingData(src, "cotrain", cfg.schedule, norm, cfg.embodiments, seed=3,
                        cfg=SampleConfig(jitter=0, p_extend=0.0))
    d = src[0].ds
    row = int(np.nonzero((data.index[:, 2] == 5) & (data.index[:, 1] == 1))[0][0])
    s, p = data[(row, 7)], data.indices(row, 7)
    rows = p["dense_actions"] + p["sparse_actions"]
    raw_state = torch.zeros(32)
    raw_state[:14] = torch.from_numpy(d.state(1)[5])
    back = st.denormalize_actions(s["actions"], raw_state)
    assert torch.allclose(back[:, :14], torch.from_numpy(d.action(1)[rows]), atol=1e-4)
    # an offset of zero on the arm joints is "hold the start state"
    hold = st.denormalize_actions((-st.action_mean / st.action_std)[None], raw_state)[0]  # one row
    arm = [i for i in range(14) if i not in grip]
    assert torch.allclose(hold[arm], raw_state[arm], atol=1e-5)
    with pytest.raises(ValueError, match="start state"):
        st.denormalize_actions(s["actions"])
    absolute = compute_norm_stats(src)["aloha"]
    assert not absolute.is_delta and not torch.equal(absolute.action_std, st.action_std)
    t = st.to_tensors("aloha")
    assert NormStats.from_tensors(t, "aloha").same_as(st)
    old = {k: v for k, v in absolute.to_tensors("aloha").items() if not k.endswith("delta_mask")}
    assert not NormStats.from_tensors(old, "aloha").is_delta


def test_phase_filtering(tmp_path):
    cfg = get_preset("debug")
    no_lang = open_sources([make_dataset(tmp_path / "nolang", episodes=1, lang=False)])
    no_act = open_sources([make_dataset(tmp_path / "noact", episodes=1, actions=False)])
    args = (cfg.schedule, compute_norm_stats(no_lang), cfg.embodiments)
    assert len(TrainingData(no_lang, "idm", *args)) > 0
    with pytest.raises(NoUsableSamples, match="instruction segments") as e:
        TrainingData(no_lang, "svp", *args)
    assert "shorter than" not in str(e.value)  # the 80-frame episode is long enough: not the reason
    assert len(TrainingData(no_act, "svp", *args)) > 0
    with pytest.raises(NoUsableSamples, match="action"):
        TrainingData(no_act, "idm", *args)
    with pytest.raises(NoUsableSamples):
        TrainingData(no_act, "cotrain", *args)


def test_corrupt_dataset_names_file_and_field(tmp_path):
    root = make_dataset(tmp_path / "bad", episodes=1, length=60)
    data_file = root / "data" / "chunk-000" / "file-000.parquet"
    data_file.write_bytes(data_file.read_bytes()[:100])  # truncated
    with pytest.raises(DatasetError) as e:
        open_sources([root])
    assert str(data_file) in str(e.value) and "parquet" in str(e.value)
    root2 = make_dataset(tmp_path / "wrongemb", episodes=1, length=60)
    with pytest.raises(DatasetError, match=r"info.json: features.observation.images.head"):
        open_sources([root2], embodiment="g1-op")  # other views and 16 dof


def test_sampler_resumes_and_splits_ranks():
    full = ResumableSampler(10, 4, seed=1)
    it = iter(full)
    seq = [next(it) for _ in range(6)]
    resumed = ResumableSampler(10, 4, seed=1, start_batch=3)
    assert [next(iter(resumed)) for _ in range(1)][0] == seq[3]
    r0, r1 = ResumableSampler(10, 2, seed=1, rank=0, world=2), ResumableSampler(10, 2, seed=1, rank=1, world=2)
    assert r0.batch(2) + r1.batch(2) == seq[2]  # ranks split the same global batch
    rows = [r for b in seq[:5] for r, _ in b][:10]
    assert sorted(rows) == list(range(10))  # an epoch is a permutation


def test_latent_cache_invalidated_when_coae_changes(tmp_path):
    ds = make_dataset(tmp_path / "small", episodes=1, length=12)
    from geact_server.models.coae import CoAE
    from geact_server.training.phases import encode_clip

    torch.manual_seed(0)
    coae = CoAE(get_preset("debug").coae).eval()
    src = open_sources([ds])
    cache = LatentCache(tmp_path / "cache", coae, src)
    assert not cache.is_complete()
    cache.build()
    assert cache.is_complete()
    frames = torch.stack([resize_frames(src[0].ds.frames(0, v, [3, 9])) for v in SPEC.views])[None]
    ref = encode_clip(coae, frames)[0]  # [V, 2, N, C]
    got = torch.stack([cache.get(0, 0, v, [3, 9]) for v in SPEC.views])
    assert torch.allclose(got, ref, atol=1e-5)
    assert LatentCache(tmp_path / "cache", coae, src).is_complete()  # same weights: reused
    with torch.no_grad():
        next(coae.parameters()).add_(0.01)
    changed = LatentCache(tmp_path / "cache", coae, src)
    assert changed.key != cache.key and not changed.is_complete()
    changed.build()
    assert changed.is_complete() and not cache.dir.exists()  # the stale cache is removed


def test_short_episodes_are_named_only_when_they_are_the_reason(tmp_path):
    cfg = get_preset("debug")
    short = open_sources([make_dataset(tmp_path / "short", episodes=1, length=40)])
    with pytest.raises(NoUsableSamples, match="1 of 1 episodes are shorter than 55 frames") as e:
        TrainingData(short, "svp", cfg.schedule, compute_norm_stats(short), cfg.embodiments)
    assert "instruction segments" not in str(e.value)


def test_aloha_camera_aliases_map_to_view_slots(tmp_path):
    """lerobot's ALOHA camera names (embodiments.py view_aliases) feed the model's view slots."""
    cfg = get_preset("debug")
    cams = ("cam_high", "cam_left_wrist", "cam_right_wrist")
    (src,) = open_sources([make_dataset(tmp_path / "cams", episodes=1, views=cams)])
    assert src.view_keys == dict(zip(SPEC.views, cams, strict=True))
    assert np.array_equal(src.frames(0, "left_wrist", [1, 4]), src.ds.frames(0, "cam_left_wrist", [1, 4]))
    data = TrainingData([src], "svp", cfg.schedule, compute_norm_stats([src]), cfg.embodiments)
    s = data[(0, 0)]
    p = data.indices(0, 0)
    for vi, cam in enumerate(cams):
        assert torch.equal(s["frames"][vi], resize_frames(src.ds.frames(0, cam, p["frames"])))
    # a folder with neither name of a view fails naming both
    with pytest.raises(DatasetError, match=r"features.observation.images.top.*'top' or 'cam_high'"):
        open_sources([make_dataset(tmp_path / "partial", episodes=1, views=("cam_low",) + cams[1:])])


def test_episode_weights_repeat_drop_and_name_what_is_wrong(ds, tmp_path):
    """--episode-weights (geact_server/data/weights.py): weight k repeats an episode's rows k times, 0
    drops them, unnamed episodes weigh 1; a file naming a folder or an episode the run does not
    have, or a weight that is not an integer >= 0, is refused naming it."""
    import json

    from geact_server.data.samples import build_index
    from geact_server.data.weights import load_episode_weights, write_episode_weights

    src = open_sources([ds])
    base = build_index(src, "idm", SampleConfig(), SCHED)
    per = {e: int((base[:, 1] == e).sum()) for e in (0, 1)}
    path = write_episode_weights(tmp_path / "w.json", {str(ds): {0: 3, 1: 0}}, why="test")
    w = load_episode_weights(path, src)
    assert w == {(0, 0): 3, (0, 1): 0}
    idx = build_index(src, "idm", SampleConfig(), SCHED, w)
    assert int((idx[:, 1] == 0).sum()) == 3 * per[0] and int((idx[:, 1] == 1).sum()) == 0
    assert len(build_index(src, "idm", SampleConfig(), SCHED, {(0, 1): 2})) == per[0] + 2 * per[1]
    doc = json.loads(path.read_text())
    for table, says in [({str(tmp_path / "other"): {"0": 2}}, "is not one of the run's --data folders"),
                        ({str(ds): {"7": 2}}, "episode expected 0..1, got '7'"),
                        ({str(ds): {"0": -1}}, "expected an integer >= 0, got -1"),
                        ({str(ds): {"0": 1.5}}, "expected an integer >= 0, got 1.5")]:
        (tmp_path / "bad.json").write_text(json.dumps({**doc, "weights": table}))
        with pytest.raises(ValueError, match=says):
            load_episode_weights(tmp_path / "bad.json", src)
    (tmp_path / "bad.json").write_text(json.dumps({"weights": {}}))
    with pytest.raises(ValueError, match="format expected"):
        load_episode_weights(tmp_path / "bad.json", src)


def test_the_trainer_draws_by_the_episode_weights(ds, tmp_path):
    from geact_server.data.weights import write_episode_weights
    from geact_server.training import TrainConfig, Trainer

    def rows(**kw) -> int:
        return len(Trainer(TrainConfig(phase="idm", data=[str(ds)], out=str(tmp_path / f"run{len(kw)}"), preset="debug",
                                       steps=1, batch=1, warmup=1, progress=False, **kw)).data)

    w = write_episode_weights(tmp_path / "w.json", {str(ds): {1: 0}}, why="test")
    assert rows(episode_weights=str(w)) * 2 == rows()  # two episodes of one length: one dropped halves it
