"""The real thing: `serve` launches the gateway and the three workers as OS processes on free
loopback ports (debug preset); a robot talks HTTP and Zenoh to it; workers die, stall and come
back; SIGTERM leaves nothing behind. Every process is killed in `finally`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import zenoh

from geact_proto import ActionChunk, Observation, action_key, observation_key, packb
from geact_proto.zconfig import ZenohSettings, open_session

from services.launcher import free_port
from tests.fixtures.bodies import frame, json_body, msgpack_doc
from tests.fixtures.network import endpoint, kill_group, popen, wait_for

ROOT = Path(__file__).resolve().parents[2]
STAGE_TIMEOUT = 3.0
MSGPACK = {"content-type": "application/msgpack", "accept": "application/msgpack"}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not a leftover process, just an unreaped exit status
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _spawn(args: list[str]) -> subprocess.Popen:
    # Own session: the finally-block can kill the whole group whatever the test did.
    return popen([sys.executable, "-m", "services.cli", *args], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


# Not marked `slow` on purpose: the issue wants this real multi-process run in every test run
# (~60 s on 2 idle cores, most of it four processes importing torch at once).
def test_serve_end_to_end(tmp_path):
    http_port, ep = free_port(), endpoint(free_port())
    url = f"http://127.0.0.1:{http_port}"
    state = tmp_path / "state.json"
    procs: list[subprocess.Popen] = []
    child_pids: list[int] = []
    try:
        launcher = _spawn(["serve", "--preset", "debug", "--http-port", str(http_port), "--zenoh-listen", ep,
                           "--stage-timeout", str(STAGE_TIMEOUT), "--state-file", str(state)])
        procs.append(launcher)
        wait_for(lambda: httpx.get(f"{url}/readyz", timeout=1).status_code == 200, 150, "the stack to be ready", 0.5)
        children = {c["name"]: c["pid"] for c in json.loads(state.read_text())["children"]}
        child_pids += children.values()
        assert set(children) == {"gateway", "grounding-0", "svp-0", "idm-0"}

        # HTTP, JSON and msgpack
        r = httpx.post(f"{url}/act", json=json_body(robot_id="e2e"), timeout=30)
        assert r.status_code == 200, r.text
        chunk = ActionChunk.from_json_dict(r.json()).validate_for("aloha")
        assert chunk.actions.shape == (52, 14)
        assert {"grounding", "encode", "plan", "idm", "total"} <= set(chunk.timing_ms)
        r = httpx.post(f"{url}/act", content=packb(msgpack_doc()), headers=MSGPACK, timeout=30)
        assert ActionChunk.unpackb(r.content).actions.shape == (52, 14)
        assert httpx.get(f"{url}/metadata").json()["model"] == "geact-debug"
        assert "geact_stage_seconds_bucket" in httpx.get(f"{url}/metrics").text

        # Zenoh: the chunk of a POST is published; an observation put yields a chunk.
        with open_session(ZenohSettings(connect=(ep,))) as robot:
            sub = robot.declare_subscriber(action_key("e2e"), zenoh.handlers.FifoChannel(16))
            time.sleep(0.5)
            r = httpx.post(f"{url}/act", json=json_body(robot_id="e2e"), timeout=30)
            assert ActionChunk.unpackb(sub.handler.recv().payload.to_bytes()).chunk_id == r.json()["chunk_id"]
            obs = Observation(embodiment="aloha", instruction="open the drawer", state=np.zeros(14, np.float32),
                              images={v: frame(i) for i, v in enumerate(("top", "left_wrist", "right_wrist"))})
            robot.put(observation_key("e2e"), obs.packb())
            assert ActionChunk.unpackb(sub.handler.recv().payload.to_bytes()).robot_id == "e2e"
            sub.undeclare()

        # A dead worker: 503 naming the stage within its timeout + 1 s.
        os.kill(children["idm-0"], signal.SIGKILL)
        time.sleep(0.2)
        t0 = time.monotonic()
        r = httpx.post(f"{url}/act", json=json_body(), timeout=30)
        assert r.status_code == 503 and r.json()["error"]["stage"] == "idm", r.text
        assert time.monotonic() - t0 < STAGE_TIMEOUT + 1
        assert "idm" in httpx.get(f"{url}/readyz").json()["missing"]

        # It comes back: served again, nothing else restarted.
        idm = _spawn(["worker", "idm", "--connect", ep, "--preset", "debug"])
        procs.append(idm)
        wait_for(lambda: httpx.get(f"{url}/readyz", timeout=1).status_code == 200, 60, "idm back", 0.25)
        assert httpx.post(f"{url}/act", json=json_body(), timeout=30).status_code == 200

        # A stalled worker (SIGSTOP keeps its connection and token): 503 within timeout + 1 s.
        os.kill(idm.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        r = httpx.post(f"{url}/act", json=json_body(), timeout=30)
        elapsed = time.monotonic() - t0
        assert r.status_code == 503 and r.json()["error"]["stage"] == "idm", r.text
        assert elapsed < STAGE_TIMEOUT + 1, elapsed
        os.kill(idm.pid, signal.SIGCONT)
        assert httpx.post(f"{url}/act", json=json_body(), timeout=30).status_code == 200

        # SIGTERM on the launcher stops every child it started.
        launcher.send_signal(signal.SIGTERM)
        assert launcher.wait(20) == 0
        left = [pid for pid in child_pids if _alive(pid)]
        assert not left, f"children still running after SIGTERM: {left}"
        idm.send_signal(signal.SIGTERM)
        assert idm.wait(15) == 0  # a worker alone also exits cleanly on SIGTERM
    finally:
        for p in procs:
            kill_group(p)
        for pid in child_pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
