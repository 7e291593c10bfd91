"""LeRobot v3 reader/writer: write -> read back identically; corrupt datasets fail naming file + field."""

import json
from pathlib import Path

import numpy as np
import pytest

from geact_proto.dataset import DatasetError, Episode, LeRobotReader, LeRobotWriter, Segment

VIEWS = ("top", "left_wrist")
SIZE = (64, 96)


def _episode(t, seed, actions=True):
    rng = np.random.default_rng(seed)
    frames = {v: rng.integers(0, 256, (t, *SIZE, 3), dtype=np.uint8) for v in VIEWS}
    return Episode(frames=frames, state=rng.normal(size=(t, 14)).astype(np.float32),
                   action=rng.normal(size=(t, 14)).astype(np.float32) if actions else None,
                   segments=[Segment(0, t // 2, "pick up the red cube"), Segment(t // 2, t, "place it in the bowl")])


@pytest.fixture()
def written(tmp_path):
    eps = [_episode(20, 0), _episode(13, 1)]
    with LeRobotWriter(tmp_path / "ds", fps=30, views=VIEWS, image_size=SIZE, lossless=True) as w:
        for e in eps:
            w.add_episode(e)
    return tmp_path / "ds", eps


def test_round_trip_is_identical(written):
    root, eps = written
    ds = LeRobotReader(root)
    assert len(ds) == 2 and ds.fps == 30 and ds.views == VIEWS
    for i, e in enumerate(eps):
        back = ds.episode(i)
        assert back.length == e.length
        assert np.array_equal(back.state, e.state) and np.array_equal(back.action, e.action)
        assert back.segments == e.segments
        for v in VIEWS:
            assert np.array_equal(back.frames[v], e.frames[v]), v
    assert np.array_equal(ds.frames(1, "top", [12, 0, 5]), eps[1].frames["top"][[12, 0, 5]])
    assert set(ds.tasks.values()) == {"pick up the red cube", "place it in the bowl"}
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 33


def test_dataset_without_actions(tmp_path):
    with LeRobotWriter(tmp_path / "ds", fps=30, views=VIEWS, image_size=SIZE, lossless=True) as w:
        w.add_episode(_episode(10, 0, actions=False))
    ds = LeRobotReader(tmp_path / "ds")
    assert not ds.has_action and ds.action(0) is None and ds.state(0).shape == (10, 14)


def test_missing_info_names_file(tmp_path):
    with pytest.raises(DatasetError, match="info.json"):
        LeRobotReader(tmp_path)


def test_inconsistent_total_frames_names_field(written):
    root, _ = written
    p = root / "meta" / "info.json"
    info = json.loads(p.read_text())
    info["total_frames"] = 99
    p.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="total_frames"):
        LeRobotReader(root)


def test_truncated_parquet_names_file(written):
    root, _ = written
    f = next((root / "data").glob("chunk-*/file-*.parquet"))
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(DatasetError, match="file-000.parquet"):
        LeRobotReader(root)


def test_missing_video_names_view(written):
    root, _ = written
    next((root / "videos" / "observation.images.left_wrist").rglob("*.mp4")).unlink()
    with pytest.raises(DatasetError, match="observation.images.left_wrist"):
        LeRobotReader(root)


def test_writer_rejects_bad_episode(tmp_path):
    w = LeRobotWriter(tmp_path / "ds", fps=30, views=VIEWS, image_size=SIZE)
    bad = _episode(5, 0)
    bad.frames["top"] = bad.frames["top"][:, :10]
    with pytest.raises(ValueError, match="frames\\[top\\]"):
        w.add_episode(bad)


# -- the LeRobot v3 layout as lerobot writes and reads it -----------------------------------------

def test_tasks_parquet_has_the_task_as_its_pandas_index(written):
    """lerobot reads meta/tasks.parquet with pandas and takes the task string from the index."""
    import pyarrow.parquet as pq

    root, _ = written
    t = pq.read_table(root / "meta" / "tasks.parquet")
    pandas_meta = json.loads(t.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]
    assert t.column("task").to_pylist() == ["pick up the red cube", "place it in the bowl"]
    assert t.column("task_index").to_pylist() == [0, 1]
    import pandas as pd  # the `test` extra's: lerobot's own reader

    df = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert list(df.index) == ["pick up the red cube", "place it in the bowl"] and list(df.task_index) == [0, 1]


def test_reads_the_old_plain_column_tasks_layout(written):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, eps = written
    pq.write_table(pa.table({"task_index": [0, 1], "task": ["pick up the red cube", "place it in the bowl"]}),
                   root / "meta" / "tasks.parquet")  # no pandas metadata: the writer's layout before the fix
    ds = LeRobotReader(root)
    assert ds.tasks == {0: "pick up the red cube", 1: "place it in the bowl"}
    assert ds.segments(0) == eps[0].segments


def test_reads_a_pandas_index_without_a_task_name(written):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, _ = written
    meta = {"index_columns": ["__index_level_0__"], "columns": []}
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={b"pandas": json.dumps(meta).encode()})
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": ["a", "b"]}, schema=schema),
                   root / "meta" / "tasks.parquet")
    assert LeRobotReader(root).tasks == {0: "a", 1: "b"}


FIXTURE_V0 = Path(__file__).parents[1] / "fixtures" / "geact_writer_v0"


def _v0_episode(ep, t):
    """The content of tests/fixtures/geact_writer_v0 (see tests/fixtures/README.md)."""
    size, views = (24, 32), ("top", "left_wrist", "right_wrist")
    y, x = np.mgrid[0:size[0], 0:size[1]]
    k = np.arange(t)[:, None, None]
    frames = {}
    for vi, v in enumerate(views):
        r = (x[None] * 6 + k * 5 + 40 * vi + 17 * ep) % 256
        g = (y[None] * 8 + k * 3) % 256
        b = np.broadcast_to((x[None] + y[None] + vi * 50) % 256, r.shape)
        frames[v] = np.stack([r, g, b], -1).astype(np.uint8)
    st = np.random.default_rng(ep).normal(size=(t, 14)).astype(np.float32)
    return Episode(frames=frames, state=st, action=st + 0.5,
                   segments=[Segment(0, t // 2, "pick the red cube"), Segment(t // 2, t, "place it on the plate")])


def test_reads_a_dataset_of_the_previous_writer():
    """A folder written before files rolled and tasks.parquet changed layout reads as it did."""
    ds = LeRobotReader(FIXTURE_V0)
    assert len(ds) == 2 and ds.views == ("top", "left_wrist", "right_wrist")
    assert ds.tasks == {0: "pick the red cube", 1: "place it on the plate"}
    for i, t in enumerate((6, 4)):
        want, back = _v0_episode(i, t), ds.episode(i)
        assert back.segments == want.segments
        assert np.array_equal(back.state, want.state) and np.array_equal(back.action, want.action)
        assert all(np.array_equal(back.frames[v], want.frames[v]) for v in ds.views)
        assert np.allclose(ds.timestamps(i), np.arange(t) / 30)


def test_files_roll_by_size_into_chunks(tmp_path):
    """Tiny size limits and 2 files per chunk: data and videos spread over chunk-000/001 files,
    each episode records its file, and the reader follows it back to identical episodes."""
    eps = [_episode(12, s) for s in range(5)]
    root = tmp_path / "ds"
    with LeRobotWriter(root, fps=30, views=VIEWS, image_size=SIZE, lossless=True, chunks_size=2,
                       data_files_size_in_mb=0.004, video_files_size_in_mb=0.3) as w:
        for e in eps:
            w.add_episode(e)
    data_files = sorted(p.relative_to(root).as_posix() for p in (root / "data").rglob("*.parquet"))
    assert len(data_files) >= 3 and "data/chunk-001/file-000.parquet" in data_files, data_files
    videos = sorted((root / "videos" / "observation.images.top").rglob("*.mp4"))
    assert len(videos) >= 2
    ds = LeRobotReader(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["chunks_size"] == 2 and info["data_files_size_in_mb"] == 0.004
    assert len({ds.data_file(i) for i in range(5)}) == len(data_files)
    assert len({ds.video_file("top", i) for i in range(5)}) == len(videos)
    assert ds.data_file(0) == (0, 0) and ds.video_file("top", 0) == (0, 0)
    for i, e in enumerate(eps):
        back = ds.episode(i)
        assert np.array_equal(back.state, e.state) and back.segments == e.segments
        assert all(np.array_equal(back.frames[v], e.frames[v]) for v in VIEWS), i
    # each file holds whole episodes: its row count is the sum of the lengths of the episodes naming it
    import pyarrow.parquet as pq
    for f in data_files:
        c, n = int(f.split("chunk-")[1][:3]), int(f.split("file-")[1][:3])
        assert pq.read_metadata(root / f).num_rows == sum(ds.length(i) for i in range(5) if ds.data_file(i) == (c, n))


def test_reader_follows_the_recorded_data_file(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / "ds"
    with LeRobotWriter(root, fps=30, views=VIEWS, image_size=SIZE, lossless=True,
                       data_files_size_in_mb=0.004) as w:
        for s in range(3):
            w.add_episode(_episode(12, s))
    ep_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(ep_file)
    assert t.column("data/file_index").to_pylist() == [0, 1, 2]
    bad = t.set_column(t.schema.get_field_index("data/file_index"), "data/file_index", pa.array([0, 2, 2]))
    pq.write_table(bad, ep_file)
    with pytest.raises(DatasetError, match=r"file-002.parquet: episode 1.dataset_from_index"):
        LeRobotReader(root)


def test_segments_come_from_task_index_runs_without_a_segments_column(written):
    """lerobot records the task per frame (task_index) and has no `segments` column."""
    import pyarrow.parquet as pq

    root, eps = written
    ep_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(ep_file)
    pq.write_table(t.drop_columns(["segments"]), ep_file)
    ds = LeRobotReader(root)
    for i, e in enumerate(eps):
        assert ds.segments(i) == e.segments
        assert ds.frame_tasks(i) == [s.instruction for s in e.segments for _ in range(s.end - s.start)]


def test_segments_from_task_index():
    from geact_proto.dataset.reader import segments_from_task_index

    tasks = {0: "a", 1: "b", 2: " "}
    got = segments_from_task_index(np.array([0, 0, 1, 1, 1, -1, -1, 0, 2]), tasks)
    assert got == [Segment(0, 2, "a"), Segment(2, 5, "b"), Segment(7, 8, "a")]  # -1 and blank text: none
    assert segments_from_task_index(np.array([], dtype=np.int64), tasks) == []


def test_columns_read_as_numpy_from_fixed_and_variable_lists():
    import pyarrow as pa

    from geact_proto.dataset.reader import column_numpy

    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    fixed = pa.table({"x": pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), 3)})
    var = pa.table({"x": pa.array(a.tolist(), pa.list_(pa.float32()))})
    for t in (fixed, var, pa.concat_tables([fixed.slice(0, 1), fixed.slice(1)])):
        got = column_numpy(t, "x", "f")
        assert isinstance(got, np.ndarray) and got.dtype == np.float32 and np.array_equal(got, a)
    assert np.array_equal(column_numpy(fixed.slice(2), "x", "f"), a[2:])
    with pytest.raises(DatasetError, match=r"x\[row 1\]"):
        column_numpy(pa.table({"x": pa.array([[1.0, 2.0], [3.0]])}), "x", "f")


def test_reads_only_the_columns_it_needs(written):
    """Extra data columns (another feature, images stored inline) and extra list-typed episode
    columns are neither loaded nor converted: a ragged one would fail the NumPy conversion."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, eps = written
    data = next((root / "data").rglob("*.parquet"))
    t = pq.read_table(data)
    pq.write_table(t.append_column("observation.effort", pa.array([[1.0] * (i % 3) for i in range(t.num_rows)])), data)
    ep_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    e = pq.read_table(ep_file)
    pq.write_table(e.append_column("stats/action/mean", pa.array([[0.0], [0.0, 1.0]]))
                   .append_column("language", pa.array([["a"], []])), ep_file)
    ds = LeRobotReader(root)
    assert np.array_equal(ds.state(1), eps[1].state) and ds.segments(1) == eps[1].segments
