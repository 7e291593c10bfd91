"""The lerobot side of the interoperability check; runs in `.venv-lerobot` (lerobot 0.7, Python 3.12).

    python tests/interop/lerobot_side.py write ROOT EXPECTED.npz [--episodes 2 --length 60]
        writes an ALOHA-shaped dataset with lerobot's own API (LeRobotDataset.create, add_frame,
        save_episode, finalize; cameras cam_high / cam_left_wrist / cam_right_wrist; lerobot's
        default video codec), then loads it back with LeRobotDataset and saves what lerobot reads
        to EXPECTED.npz (see `dump`).
    python tests/interop/lerobot_side.py load ROOT OUT.npz [--frame-stride K]
        loads any local v3 folder (e.g. one `robot_client record` wrote) with LeRobotDataset,
        offline, and saves what it reads to OUT.npz.

This file imports no geact code (the two packages never share an environment), and lerobot only
inside the functions, so the main suite can import `content()` to regenerate the frames, state
and actions that `write` fed in.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")  # lerobot's ALOHA camera names
JOINTS = tuple(f"{side}_{j}" for side in ("left", "right")
               for j in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper"))
SIZE = (64, 96)  # H, W: the 2:3 of 256x384, small enough for a committed fixture
FPS = 30
TASKS = ("pick the red cube", "place it on the plate")


def content(episode: int, length: int) -> dict:
    """What `write` feeds lerobot for one episode: frames per camera (smooth, moving gradients
    that a lossy codec keeps well), state, action and each frame's task."""
    y, x = np.mgrid[0:SIZE[0], 0:SIZE[1]].astype(np.float64)
    frames = {}
    for c, cam in enumerate(CAMERAS):
        k = np.arange(length, dtype=np.float64)[:, None, None]
        r = 128 + 100 * np.sin(x[None] / 15 + k / 8 + c + episode)
        g = 128 + 100 * np.cos(y[None] / 11 - k / 10 + 2 * c)
        b = np.broadcast_to(60 + 40 * c + 0 * k + (x + y)[None] / 2, r.shape)
        frames[cam] = np.clip(np.stack([r, g, b], -1), 0, 255).round().astype(np.uint8)
    t = np.linspace(0, 1, length, dtype=np.float32)[:, None]
    state = (np.sin(5 * t + np.arange(14) + episode) * 0.5).astype(np.float32)
    action = (state + 0.05 * np.cos(3 * t + np.arange(14))).astype(np.float32)
    # episode 0 follows one task throughout; the others switch half-way (two task_index runs)
    tasks = [TASKS[0]] * length if episode == 0 else [TASKS[0]] * (length // 2) + [TASKS[1]] * (length - length // 2)
    return {"frames": frames, "state": state, "action": action, "tasks": tasks}


def write(root: Path, episodes: int, length: int) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": list(JOINTS)},
        "action": {"dtype": "float32", "shape": (14,), "names": list(JOINTS)},
        **{f"observation.images.{cam}": {"dtype": "video", "shape": (*SIZE, 3),
                                         "names": ["height", "width", "channels"]} for cam in CAMERAS},
    }
    ds = LeRobotDataset.create(repo_id="geact/lerobot_aloha_fixture", fps=FPS, features=features, root=root,
                               robot_type="aloha", use_videos=True, image_writer_threads=0)
    for e in range(episodes):
        c = content(e, length)
        for f in range(length):
            ds.add_frame({"observation.state": c["state"][f], "action": c["action"][f], "task": c["tasks"][f],
                          **{f"observation.images.{cam}": c["frames"][cam][f] for cam in CAMERAS}})
        ds.save_episode(parallel_encoding=False)
    ds.finalize()


def dump(root: Path, out: Path, frame_stride: int = 1) -> None:
    """Save what lerobot's LeRobotDataset reads: per row episode_index, frame_index, index,
    timestamp, observation.state, action, task (JSON list); frames of every camera as uint8
    [K, H, W, 3] for the rows `frame_rows` (every `frame_stride`-th row, and each episode's last)."""
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("geact/interop", root=root)
    cams = list(ds.meta.video_keys)
    n = len(ds)
    ends = {int(ds.meta.episodes[i]["dataset_to_index"]) - 1 for i in range(ds.meta.total_episodes)}
    frame_rows = sorted(set(range(0, n, frame_stride)) | ends)
    cols = {k: [] for k in ("episode_index", "frame_index", "index", "timestamp", "observation.state", "action")}
    tasks, images = [], {c: [] for c in cams}
    hf = ds.hf_dataset.with_format("numpy")
    for i in range(n):
        if i in frame_rows:
            item = ds[i]  # decodes every camera (lerobot's video backend)
            for c in cams:
                images[c].append((item[c].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
            row = {k: np.asarray(item[k]) for k in cols}
            task = item["task"]
        else:  # tabular only: the same columns lerobot's __getitem__ returns, without decoding video
            r = hf[i]
            row = {k: np.asarray(r[k]) for k in cols}
            task = str(ds.meta.tasks.iloc[int(r["task_index"])].name)
        for k in cols:
            cols[k].append(row[k])
        tasks.append(task)
    arrays = {k.replace(".", "_"): np.stack(v) for k, v in cols.items()}
    arrays.update({f"frames_{c.split('.')[-1]}": np.stack(v) for c, v in images.items()})
    meta = {"lerobot_version": lerobot.__version__, "cameras": [c.split(".")[-1] for c in cams],
            "tasks": tasks, "frame_rows": frame_rows, "fps": ds.fps, "codec": {
                c.split(".")[-1]: ds.meta.features[c].get("info", {}).get("video.codec") for c in cams}}
    np.savez_compressed(out, meta=np.array(json.dumps(meta)), **arrays)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("cmd", choices=("write", "load"))
    p.add_argument("root", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--length", type=int, default=60)
    p.add_argument("--frame-stride", type=int, default=1)
    a = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if a.cmd == "write":
        write(a.root, a.episodes, a.length)
    dump(a.root, a.out, a.frame_stride)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
