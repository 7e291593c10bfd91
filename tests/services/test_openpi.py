"""openpi clients against the gateway's openpi websocket (services/gateway/openpi.py), driven by
the PyPI package openpi-client itself: metadata on connect, `infer` on an ALOHA observation (CHW
224x224 images), ActionChunkBroker on top, field-naming errors on a connection that survives them,
token auth, the CLI wiring, and the simulated robot through `robot_client`'s openpi adapter.

The stack is the in-process one of tests/fixtures/stack.py (debug preset, worker threads on a loopback
Zenoh endpoint, the gateway app under TestClient, whose event loop also runs the websocket server
on a free port), plus one real `geact gateway --openpi-port` process (no workers: it only has to
start, answer with metadata and report a missing stage as a text frame).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

openpi_client = pytest.importorskip(
    "openpi_client", reason="openpi-client is not installed: pip install --no-deps openpi-client (see pyproject)")
from openpi_client import action_chunk_broker, image_tools, websocket_client_policy  # noqa: E402
from websockets.exceptions import InvalidStatus  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from geact_proto import ActionChunk, Observation  # noqa: E402
from geact_proto.zconfig import ZenohSettings  # noqa: E402

from services.batching import BatchSettings  # noqa: E402
from services.gateway import GatewaySettings, StageTimeouts, create_app  # noqa: E402
from services.gateway.openpi import OpenpiSettings  # noqa: E402
from services.gateway.openpi_obs import to_view_image  # noqa: E402
from services.launcher import free_port  # noqa: E402
from tests.fixtures.bodies import frame  # noqa: E402
from tests.fixtures.network import endpoint, popen, wait_for  # noqa: E402
from tests.fixtures.stack import inprocess_stack  # noqa: E402

# openpi-client 0.1.2 itself calls websockets' connect() outside a context manager.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
ROOT = Path(__file__).resolve().parents[2]
CAMS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def aloha_obs(seed: int = 0, size=(224, 224), chw: bool = True, **over) -> dict:
    """What openpi's ALOHA examples send: uint8 CHW images resized with padding on the client."""
    rng = np.random.default_rng(seed)
    images = {}
    for cam in CAMS:
        img = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
        images[cam] = np.transpose(img, (2, 0, 1)) if chw else img
    obs = {"images": images, "state": rng.normal(0, 0.1, 14), "prompt": "pick up the red cube"}
    obs.update(over)
    return obs


def envelope(err: BaseException) -> dict:
    """The JSON envelope on the last line of the server's text frame (openpi-client raises it)."""
    return json.loads(str(err).strip().splitlines()[-1])["error"]


@pytest.fixture(scope="module")
def stack(debug_policy):
    with inprocess_stack(debug_policy, suffix="o", batch=BatchSettings(8, 1.0), stage_timeout=20.0,
                         openpi=OpenpiSettings(port=0)) as s:
        client = s.client
        client.openpi_port = client.app.state.openpi.port
        yield client


@pytest.fixture(scope="module")
def policy_client(stack):
    client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", stack.openpi_port)
    yield client
    client._ws.close()


def test_metadata_and_infer(stack, policy_client):
    md = policy_client.get_server_metadata()
    assert md["protocol"] == "geact.v1" and md["model"] == "geact-debug"
    assert md["openpi"]["cameras"]["aloha"] == list(CAMS) and md["openpi"]["image_size"] == [256, 384]
    out = policy_client.infer(aloha_obs(0))
    assert isinstance(out["actions"], np.ndarray) and out["actions"].shape == (52, 14)
    assert out["actions"].dtype == np.float32 and np.isfinite(out["actions"]).all()
    assert np.asarray(out["sparse_actions"]).shape == (2, 14)
    assert out["execute_n"] == 30 and out["dt"] == pytest.approx(1 / 30)
    assert out["server_timing"]["infer_ms"] > 0 and "prev_total_ms" not in out["server_timing"]
    assert {"grounding", "encode", "plan", "idm", "parse", "total"} <= set(out["timing_ms"])
    # HWC at another size is accepted too; the second reply carries openpi's prev_total_ms.
    out = policy_client.infer(aloha_obs(1, size=(480, 640), chw=False))
    assert out["actions"].shape == (52, 14) and out["server_timing"]["prev_total_ms"] > 0
    # the optional "execution" key (real-time chunking): the rows of the chunk in flight, d of them frozen
    ex = {"remaining_actions": out["actions"][30:], "delay_steps": 3}
    assert policy_client.infer(aloha_obs(1, execution=ex))["actions"].shape == (52, 14)
    metrics = stack.get("/metrics").text  # the same orchestrator and metrics as POST /act
    assert 'geact_requests_total{endpoint="openpi",status="ok"}' in metrics
    assert 'geact_request_seconds_count{endpoint="act"}' in metrics


def test_action_chunk_broker(policy_client):
    raw: list[dict] = []

    class Recording(openpi_client.base_policy.BasePolicy):
        def infer(self, obs):
            raw.append(policy_client.infer(obs))
            return raw[-1]

    broker = action_chunk_broker.ActionChunkBroker(Recording(), action_horizon=30)
    steps = [broker.infer(aloha_obs(2)) for _ in range(31)]
    assert len(raw) == 2  # one inference per 30 steps
    for i, step in enumerate(steps[:30]):
        assert step["actions"].shape == (14,) and np.array_equal(step["actions"], raw[0]["actions"][i])
        assert step["chunk_id"] == raw[0]["chunk_id"]
    assert np.asarray(steps[0]["sparse_actions"]).shape == (2, 14)  # a list: the broker leaves it whole
    assert steps[30]["chunk_id"] == raw[1]["chunk_id"] != raw[0]["chunk_id"]


def _without(d: dict, key: str) -> dict:
    return {k: v for k, v in d.items() if k != key}


BAD = [
    ("missing camera", lambda o: dict(o, images=_without(o["images"], "cam_left_wrist")), "images.cam_left_wrist"),
    ("extra camera", lambda o: dict(o, images=dict(o["images"], cam_low=o["images"]["cam_high"])), "images.cam_low"),
    ("float image", lambda o: dict(o, images=dict(o["images"], cam_high=np.zeros((3, 224, 224), np.float32))),
     "images.cam_high"),
    ("4 channels", lambda o: dict(o, images=dict(o["images"], cam_right_wrist=np.zeros((4, 9, 9), np.uint8))),
     "images.cam_right_wrist"),
    ("short state", lambda o: dict(o, state=np.zeros(13)), "state"),
    ("NaN state", lambda o: dict(o, state=np.where(np.arange(14) == 3, np.nan, 0.0)), "state[3]"),
    ("no prompt", lambda o: _without(o, "prompt"), "prompt"),
    ("empty prompt", lambda o: dict(o, prompt="  "), "prompt"),
    ("unknown field", lambda o: dict(o, wrist_force=np.zeros(6)), "wrist_force"),
    ("unknown embodiment", lambda o: dict(o, embodiment="alhoa"), "embodiment"),
    ("execution dof", lambda o: dict(o, execution={"remaining_actions": np.zeros((5, 7)), "delay_steps": 1}),
     "execution.remaining_actions"),
    ("execution delay", lambda o: dict(o, execution={"remaining_actions": np.zeros((5, 14)), "delay_steps": 6}),
     "execution.delay_steps"),
]


def test_bad_observations_name_the_field_and_keep_the_connection(policy_client):
    good = aloha_obs(3)
    for what, mutate, field in BAD:
        with pytest.raises(RuntimeError) as info:
            policy_client.infer(mutate(good))
        env = envelope(info.value)
        assert env["field"] == field and field in str(info.value).splitlines()[1], (what, str(info.value))
        assert env["code"] in ("invalid_argument", "unknown_embodiment"), (what, env)
    # A worker's own check (over the debug VLM's 192-token window) is renamed to the client's field.
    with pytest.raises(RuntimeError) as info:
        policy_client.infer(dict(good, prompt=" ".join(["x"] * 450)))
    assert envelope(info.value)["field"] == "prompt" and envelope(info.value)["stage"] == "grounding"
    # A text frame is not an observation; the socket still answers afterwards.
    policy_client._ws.send("not msgpack")
    text = policy_client._ws.recv()
    assert isinstance(text, str) and json.loads(text.splitlines()[-1])["error"]["field"] == "observation"
    assert policy_client.infer(good)["actions"].shape == (52, 14)


def test_letterbox_matches_openpi_helpers():
    """openpi's endpoint uses the policy of every path (geact_proto.letterbox), whose arithmetic is
    openpi's client-side helper: an image padded there is not resampled a second way here."""
    from geact_proto import letterbox

    for shape in [(224, 224), (480, 640), (100, 50), (256, 384), (300, 301), (1, 400)]:
        img = frame(sum(shape), shape=(*shape, 3))
        ours = letterbox(img)
        assert ours.shape == (256, 384, 3)
        if min(shape) > 1:  # openpi's helper fails on a side that would round to 0 pixels
            assert np.array_equal(ours, image_tools.resize_with_pad(img, 256, 384)), shape
        assert np.array_equal(to_view_image(np.ascontiguousarray(np.transpose(img, (2, 0, 1))), "x"), ours)


def test_token_auth(tmp_path):
    """Same token as /act; openpi-client's 'Api-Key' and 'Bearer' both accepted; 401 with the reason otherwise."""
    settings = GatewaySettings(zenoh=ZenohSettings(listen=(endpoint(free_port()),)), api_token="s3cret",
                               timeouts=StageTimeouts.uniform(2.0))
    with TestClient(create_app(settings, openpi=OpenpiSettings(port=0))) as client:
        port = client.app.state.openpi.port
        for key, received in ((None, "nothing"), ("wrong", "a wrong token")):
            with pytest.raises(InvalidStatus) as info:
                websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port, api_key=key)
            response = info.value.response
            assert response.status_code == 401 and response.headers["WWW-Authenticate"] == "Api-Key, Bearer"
            env = json.loads(response.body.decode().strip().splitlines()[-1])["error"]
            assert env["code"] == "unauthenticated" and env["field"] == "authorization"
            assert env["received"] == received and "Api-Key <GEACT_API_TOKEN>" in env["message"]
        ok = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port, api_key="s3cret")
        assert ok.get_server_metadata()["protocol"] == "geact.v1"
        for _ in range(2):  # no workers here: a 503-kind error as a text frame, the connection stays
            with pytest.raises(RuntimeError) as info:
                ok.infer(aloha_obs(4))
            assert envelope(info.value)["code"] == "unavailable"
        ok._ws.close()
        with connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": "Bearer s3cret"}) as ws:
            assert isinstance(ws.recv(), bytes)  # the metadata frame
        assert httpx.get(f"http://127.0.0.1:{port}/healthz").text == "OK\n"  # open, as /healthz on HTTP
        assert client.post("/act", json={}).status_code == 401  # /act unchanged: Bearer only


def test_robot_client_over_openpi(stack):
    """robot_client's openpi adapter (what `simulate --openpi` uses): an Observation in, a chunk out,
    and the simulated robot's loop for two re-plans."""
    from robot_client.control.loop import LoopConfig, SimLoop
    from robot_client.control.openpi_policy import OpenpiPolicyClient, parse_address
    from robot_client.control.policy import RemotePolicy
    from robot_client.sim.env import SimEnv
    from robot_client.tasks import OOD, get_task

    assert parse_address("10.0.0.2:8001") == ("10.0.0.2", 8001)
    with pytest.raises(ValueError):
        parse_address("localhost")
    obs = Observation(embodiment="aloha", instruction="stack the cups", state=np.zeros(14, np.float32),
                      images={v: frame(i) for i, v in enumerate(("top", "left_wrist", "right_wrist"))})
    with OpenpiPolicyClient(f"127.0.0.1:{stack.openpi_port}", robot_id="pi-robot") as client:
        chunk = client.act(obs)
        assert isinstance(chunk, ActionChunk) and chunk.validate_for("aloha").robot_id == "pi-robot"
        assert chunk.execute_n == 30 and "server.infer_ms" in chunk.timing_ms
        episode = get_task("pick-red-cube-left").episode(0, OOD())
        env = SimEnv(episode.scene, render=True)
        loop = SimLoop(env, RemotePolicy(client), lambda _: episode.goal, LoopConfig(robot_id="pi-robot"))
        try:
            res = loop.run(episode, max_steps=60)
        finally:
            loop.close()
            env.close()
        assert res.calls == 2 and res.failed_calls == 0 and res.rejected_chunks == 0 and res.steps == 60, res
        # --execution rtc over openpi: the execution state rides as the gateway's extra "execution" key
        env = SimEnv(episode.scene, render=True)
        rtc = LoopConfig(robot_id="pi-robot", execution="rtc", delay_steps=3)
        loop = SimLoop(env, RemotePolicy(client), lambda _: episode.goal, rtc)
        try:
            res = loop.run(episode, max_steps=40)
        finally:
            loop.close()
            env.close()
        assert res.calls == 2 and res.failed_calls == 0 and res.extra["chunks"][1]["frozen"] == 3, res


def test_cli_wiring(monkeypatch):
    from typer.testing import CliRunner

    import services.cli as scli
    from robot_client.cli import app as robot_app
    from robot_client.control.run import RunConfig
    from services.launcher import ServeSettings, Stack

    spawned = []
    monkeypatch.setattr(Stack, "_spawn", lambda self, name, args: spawned.append((name, args)))
    Stack(ServeSettings(preset="debug", openpi_port=8001)).start()
    gateway_args = dict(spawned)["gateway"]
    assert gateway_args[gateway_args.index("--openpi-port") + 1] == "8001"
    spawned.clear()
    Stack(ServeSettings(preset="debug")).start()
    assert "--openpi-port" not in dict(spawned)["gateway"]  # off unless given

    import typer
    app = typer.Typer()
    scli.register(app)
    runner = CliRunner()
    for cmd in ("serve", "gateway"):
        assert "--openpi-port" in runner.invoke(app, [cmd, "--help"], env={"COLUMNS": "200"}).output
    assert "--openpi" in runner.invoke(robot_app, ["simulate", "--help"], env={"COLUMNS": "200"}).output
    assert RunConfig(task="pick-red-cube-left", policy="remote", openpi="127.0.0.1:8001").openpi
    with pytest.raises(ValueError):
        RunConfig(task="pick-red-cube-left", policy="remote", openpi="127.0.0.1:8001", zenoh="tcp/127.0.0.1:7447")


def test_gateway_process_serves_openpi(tmp_path):
    """`geact gateway --openpi-port P` as its own process: metadata on connect, then (no workers
    started) a missing stage reported as a text frame; SIGTERM stops it."""
    http_port, ws_port, ep = free_port(), free_port(), endpoint(free_port())
    log = open(tmp_path / "gateway.log", "wb")
    p = popen([sys.executable, "-m", "services.cli", "gateway", "--zenoh-listen", ep, "--http-port",
                          str(http_port), "--openpi-port", str(ws_port), "--stage-timeout", "2"], cwd=ROOT,
                         start_new_session=True, stdout=log, stderr=subprocess.STDOUT,
                         env=dict(os.environ, GEACT_API_TOKEN="tok"))
    try:
        wait_for(lambda: httpx.get(f"http://127.0.0.1:{http_port}/healthz", timeout=1).status_code == 200, 60,
                 "the gateway process", 0.25)
        client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", ws_port, api_key="tok")
        assert client.get_server_metadata()["openpi"]["embodiment"] == "aloha"
        with pytest.raises(RuntimeError) as info:
            client.infer(aloha_obs(5))
        assert envelope(info.value)["code"] == "unavailable"
        client._ws.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(20) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after a clean shutdown
        assert b"Application shutdown complete" in (tmp_path / "gateway.log").read_bytes()
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
        log.close()


def test_view_aliases_in_the_registry():
    from geact_proto import Embodiment, ValidationFailure, get_embodiment

    aloha = get_embodiment("aloha")
    assert aloha.alias_to_view == {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}
    base = dict(name="x", dof=1, views=("a", "b"), joint_names=("j",), joint_units=("rad",))
    Embodiment(**base, view_aliases=(("cam_a", "a"),))
    for bad in ((("cam", "c"),), (("cam", "a"), ("cam", "b")), (("b", "a"),)):  # no such view, twice, another view
        with pytest.raises(ValidationFailure) as info:
            Embodiment(**base, view_aliases=bad)
        assert info.value.field == "x.view_aliases"


def test_four_clients_at_once_are_all_served_and_never_see_a_traceback(stack):
    """openpi's own server runs infer on its event loop (openpi #717) and sends tracebacks (#1039):
    here 4 connections infer at once and each gets its own chunk; a bad observation on each gets a
    text frame that names the field and carries no traceback. (Throughput: benchmarks.openpi_clients.)"""
    import threading

    clients = [websocket_client_policy.WebsocketClientPolicy("127.0.0.1", stack.openpi_port) for _ in range(4)]
    got, said = [None] * 4, [None] * 4
    go = threading.Barrier(4)

    def work(i: int) -> None:
        go.wait()
        got[i] = clients[i].infer(aloha_obs(100 + i))["actions"].shape
        try:
            clients[i].infer({k: v for k, v in aloha_obs(i).items() if k != "state"})
        except RuntimeError as e:
            said[i] = str(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    for c in clients:
        c._ws.close()
    assert got == [(52, 14)] * 4
    assert all(s is not None and envelope(RuntimeError(s))["field"] == "state" for s in said), said
    assert not any("Traceback" in s or 'File "' in s for s in said), said
