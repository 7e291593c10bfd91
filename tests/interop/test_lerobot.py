"""LeRobot interoperability, against the lerobot package itself.

Always: tests/fixtures/lerobot_aloha, a dataset that lerobot 0.7.1 wrote (create / add_frame /
save_episode; cameras cam_high, cam_left_wrist, cam_right_wrist; AV1 video; the task as the index
of meta/tasks.parquet), reads with our reader exactly as lerobot's LeRobotDataset read it
(expected.npz beside it), and trains svp, idm and cotrain with `geact train`.

With `.venv-lerobot` (tests marked `lerobot`): the two-way check live, each side in its own
environment. (1) A dataset from `robot_client record` loads with lerobot's LeRobotDataset (local
root, offline) with equal frames, actions, state, timestamps and task strings. (2) A dataset
written just now by lerobot's own API reads with our reader and trains with `geact train`.
`make lerobot-setup` builds the environment; `make test-slow` (CI, after `make test`) builds it
and runs these with GEACT_REQUIRE_LEROBOT=1, so a broken environment fails instead of skipping.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geact_proto.dataset import LeRobotReader

from tests.interop import lerobot_side

REPO = Path(__file__).resolve().parents[2]
LEROBOT_PY = REPO / ".venv-lerobot" / "bin" / "python"
SIDE = Path(__file__).with_name("lerobot_side.py")
FIXTURE = REPO / "tests" / "fixtures" / "lerobot_aloha"
OURS = {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}


def _missing(why: str) -> None:
    """Skip saying what is missing, or fail where the environment was promised (make test-slow)."""
    if os.environ.get("GEACT_REQUIRE_LEROBOT") == "1":
        pytest.fail(f"GEACT_REQUIRE_LEROBOT=1 but {why}")
    pytest.skip(why)


def lerobot_python() -> Path:
    """The interpreter of .venv-lerobot, or skip saying how to get it."""
    if not LEROBOT_PY.exists():
        _missing(f"{LEROBOT_PY} is missing: `make lerobot-setup` builds .venv-lerobot (lerobot 0.7.1 from PyPI on "
                 f"Python >= 3.12 with its own CUDA torch build, run on the CPU: ~6 GB, ~15 min; it cannot share "
                 f".venv), then `make lerobot-check` runs tests/interop; `make test-slow` does both")
    r = subprocess.run([str(LEROBOT_PY), "-c", "import lerobot; print(lerobot.__version__)"], capture_output=True,
                       text=True, timeout=300)
    if r.returncode != 0:
        _missing(f"{LEROBOT_PY} cannot import lerobot (remove .venv-lerobot; `make lerobot-setup` rebuilds it): "
                 f"{r.stderr.strip()[-300:]}")
    return LEROBOT_PY


def run_lerobot(*args: str, timeout: int = 1800) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", OMP_NUM_THREADS="1")
    r = subprocess.run([str(lerobot_python()), str(SIDE), *args], capture_output=True, text=True, env=env,
                       timeout=timeout)
    assert r.returncode == 0, f"lerobot side failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-6000:]}"


def load_expected(path: Path) -> tuple[dict, dict]:
    z = np.load(path)
    return json.loads(str(z["meta"])), {k: z[k] for k in z.files if k != "meta"}


def assert_same_as_lerobot(ds: LeRobotReader, expected: Path, *, exact_frames: bool) -> dict:
    """Every row lerobot read (episode/frame/global index, timestamp, state, action, task string)
    equals ours; every frame lerobot decoded equals ours (within 2/255 for lossy video, whose two
    decoders may round the colour conversion differently). Returns lerobot's metadata."""
    meta, z = load_expected(expected)
    ep = z["episode_index"].astype(int)
    assert len(ep) == ds.info["total_frames"] and len(set(ep.tolist())) == len(ds)
    rows = {}  # global row -> (episode, frame)
    for e in range(len(ds)):
        sel = np.flatnonzero(ep == e)
        assert len(sel) == ds.length(e)
        assert np.array_equal(z["frame_index"][sel], np.arange(ds.length(e)))
        assert np.array_equal(z["timestamp"][sel].astype(np.float32), ds.timestamps(e))
        assert np.array_equal(z["observation_state"][sel].astype(np.float32), ds.state(e))
        assert np.array_equal(z["action"][sel].astype(np.float32), ds.action(e))
        assert [meta["tasks"][i] for i in sel] == ds.frame_tasks(e)
        segs = ds.segments(e)  # the instruction of every frame = the task lerobot gives it
        assert [s.instruction for s in segs for _ in range(s.end - s.start)] == [meta["tasks"][i] for i in sel]
        rows.update({int(i): (e, k) for k, i in enumerate(sel)})
    worst = 0
    for cam in meta["cameras"]:
        got = z[f"frames_{cam}"]
        assert len(got) == len(meta["frame_rows"])
        for j, row in enumerate(meta["frame_rows"]):
            e, k = rows[row]
            ours = ds.frames(e, cam, [k])[0]
            diff = np.abs(ours.astype(int) - got[j].astype(int))
            worst = max(worst, int(diff.max()))
            if exact_frames:
                assert diff.max() == 0, (cam, row)
            else:
                assert diff.max() <= 2 and diff.mean() < 0.5, (cam, row, diff.max(), diff.mean())
    meta["worst_frame_diff"] = worst
    return meta


def assert_content_matches_what_was_fed(ds: LeRobotReader) -> None:
    """The arrays are exactly what lerobot_side.write fed lerobot; the frames as close as the codec keeps them."""
    for e in range(len(ds)):
        c = lerobot_side.content(e, ds.length(e))
        assert np.array_equal(ds.state(e), c["state"]) and np.array_equal(ds.action(e), c["action"])
        assert ds.frame_tasks(e) == c["tasks"]
        for cam in lerobot_side.CAMERAS:
            err = np.abs(ds.frames(e, cam, [0, ds.length(e) - 1]).astype(int) - c["frames"][cam][[0, -1]].astype(int))
            assert err.mean() < 4, (e, cam, err.mean())


def assert_trains(root: Path, tmp_path: Path) -> None:
    """svp and cotrain (which need instructions) and idm each run a step with `geact train`."""
    from geact_cli import app

    runner = CliRunner()
    for phase in ("svp", "idm", "cotrain"):
        out = tmp_path / f"train-{phase}"
        r = runner.invoke(app, ["train", phase, "--preset", "debug", "--data", str(root), "--out", str(out),
                                "--steps", "1", "--batch", "1", "--log-every", "1", "--no-progress"])
        assert r.exit_code == 0, f"{phase}: {r.output}"
        log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
        assert np.isfinite(log[-1]["loss"]), log[-1]


def assert_lerobot_layout(ds: LeRobotReader) -> None:
    assert ds.views == ("cam_high", "cam_left_wrist", "cam_right_wrist")
    assert ds.tasks == {0: "pick the red cube", 1: "place it on the plate"}
    assert ds._segments_col is None  # lerobot has no segments column: they come from task_index
    assert [(s.start, s.end, s.instruction) for s in ds.segments(1)] == [
        (0, ds.length(1) // 2, "pick the red cube"), (ds.length(1) // 2, ds.length(1), "place it on the plate")]
    assert ds.segments(0) == [type(ds.segments(0)[0])(0, ds.length(0), "pick the red cube")]


# -- the committed fixture (no lerobot needed) ----------------------------------------------------

def test_fixture_written_by_lerobot_reads_like_lerobot_reads_it():
    ds = LeRobotReader(FIXTURE)
    assert_lerobot_layout(ds)
    meta = assert_same_as_lerobot(ds, FIXTURE.parent / "lerobot_aloha.expected.npz", exact_frames=False)
    assert meta["lerobot_version"] == "0.7.1" and set(meta["codec"].values()) == {"av1"}
    assert_content_matches_what_was_fed(ds)


def test_fixture_written_by_lerobot_trains(tmp_path):
    from geact_server.data import open_sources

    (src,) = open_sources([FIXTURE])
    assert src.embodiment == "aloha" and src.view_keys == {v: k for k, v in OURS.items()}
    assert_trains(FIXTURE, tmp_path)


# -- live, with the lerobot package in .venv-lerobot -----------------------------------------------

@pytest.mark.lerobot
def test_recording_loads_in_lerobot(tmp_path):
    lerobot_python()
    from robot_client.cli import app

    out = tmp_path / "rec"
    r = CliRunner().invoke(app, ["record", "--task", "pick-red-cube-left", "--episodes", "1", "--out", str(out),
                                 "--lossless", "--json"])
    assert r.exit_code == 0, r.output
    run_lerobot("load", str(out), str(tmp_path / "lerobot.npz"), "--frame-stride", "7")
    ds = LeRobotReader(out)
    meta = assert_same_as_lerobot(ds, tmp_path / "lerobot.npz", exact_frames=True)
    assert meta["cameras"] == ["top", "left_wrist", "right_wrist"]
    assert set(meta["tasks"]) == {ds.segments(0)[0].instruction} and "red cube" in meta["tasks"][0]


@pytest.mark.lerobot
def test_files_rolled_by_our_writer_load_in_lerobot(tmp_path):
    """Data and video files rolled by size over two chunks, as lerobot's own writer rolls them."""
    lerobot_python()
    from geact_proto.dataset import Episode, LeRobotWriter, Segment

    root = tmp_path / "rolled"
    with LeRobotWriter(root, fps=30, views=("top", "left_wrist"), image_size=(32, 48), lossless=True, chunks_size=2,
                       data_files_size_in_mb=0.004, video_files_size_in_mb=0.05, robot_type="aloha") as w:
        for e in range(5):
            rng = np.random.default_rng(e)
            st = rng.normal(size=(12, 14)).astype(np.float32)
            w.add_episode(Episode(frames={v: rng.integers(0, 256, (12, 32, 48, 3), dtype=np.uint8)
                                          for v in ("top", "left_wrist")}, state=st, action=st + 1,
                                  segments=[Segment(0, 5, f"task {e % 2}"), Segment(5, 12, "hold")]))
    ds = LeRobotReader(root)
    assert len({ds.data_file(i) for i in range(5)}) >= 3 and len({ds.video_file("top", i) for i in range(5)}) >= 2
    assert (root / "data" / "chunk-001").is_dir()
    run_lerobot("load", str(root), str(tmp_path / "lerobot.npz"))
    assert_same_as_lerobot(ds, tmp_path / "lerobot.npz", exact_frames=True)


@pytest.mark.lerobot
def test_dataset_written_by_lerobot_reads_and_trains(tmp_path):
    lerobot_python()
    root = tmp_path / "lerobot_aloha"
    run_lerobot("write", str(root), str(tmp_path / "expected.npz"), "--frame-stride", "10")
    ds = LeRobotReader(root)
    assert_lerobot_layout(ds)
    assert_same_as_lerobot(ds, tmp_path / "expected.npz", exact_frames=False)
    assert_content_matches_what_was_fed(ds)
    assert_trains(root, tmp_path)

