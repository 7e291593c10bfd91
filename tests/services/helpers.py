"""Shared helpers for the services tests: free ports, synthetic observations, encoded images."""

from __future__ import annotations

import base64
import io
import os
import signal
import socket
import subprocess
import time
from typing import Callable

import numpy as np
from PIL import Image

VIEWS = ("top", "left_wrist", "right_wrist")  # aloha's view slots


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def kill_group(p: subprocess.Popen) -> None:
    """SIGKILL a child started with start_new_session=True and everything it started."""
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait(10)


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def frame(seed: int = 0, shape=(256, 384, 3)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def encoded(arr: np.ndarray, fmt: str = "PNG") -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt)
    return buf.getvalue()


def b64(arr: np.ndarray, fmt: str = "PNG") -> str:
    return base64.b64encode(encoded(arr, fmt)).decode()


def json_body(**over) -> dict:
    body = {"embodiment": "aloha", "instruction": "pick up the red cube",
            "images": {v: b64(frame(i)) for i, v in enumerate(VIEWS)}, "state": [0.01 * i for i in range(14)]}
    body.update(over)
    return body


def msgpack_doc(**over) -> dict:
    doc = {"embodiment": "aloha", "instruction": "pick up the red cube",
           "images": {v: frame(i) for i, v in enumerate(VIEWS)}, "state": np.zeros(14, np.float32)}
    doc.update(over)
    return doc


def wait_for(pred: Callable[[], bool], timeout: float, what: str, every: float = 0.1) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if pred():
                return
        except Exception:
            pass
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
