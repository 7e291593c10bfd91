"""The whole pipeline in ONE process: gateway (TestClient) + worker threads over a loopback
Zenoh endpoint, debug preset. Fast enough to cover the serving behaviours
docs/serving.md lists (errors, retries, batching, futures)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import zenoh

from geact_proto import (
    ActionChunk,
    Observation,
    PredictedFrames,
    WireError,
    action_key,
    futures_key,
    observation_key,
    packb,
)
from geact_proto.zconfig import ZenohSettings, open_session

from services.batching import BatchSettings
from services.worker import Worker, WorkerSettings
from tests.fixtures.bodies import frame, json_body, msgpack_doc
from tests.fixtures.network import wait_for
from tests.fixtures.stack import inprocess_stack


@pytest.fixture(scope="module")
def stack(debug_policy):
    with inprocess_stack(debug_policy) as s:
        yield s


def test_readyz_waits_for_a_request_through_every_stage(stack):
    """Ready means a request of the gateway's own has already taken every route (docs/serving.md,
    "Latency": the first request paid 0.6-2.1 s in the hops): by the time /readyz said 200, each worker
    has served one request (this module's first test: no client has called yet); a new replica makes
    it warm up again, through every replica."""
    c = stack.client
    assert {w.worker_id: w.served for w in stack.workers} == {"grounding-a": 1, "svp-a": 2, "idm-a": 1}  # encode+plan
    extra = stack.add_worker("grounding", "grounding-w")
    wait_for(lambda: "grounding-w" in c.get("/readyz").json()["workers"]["grounding"], 5, "the new replica")
    wait_for(lambda: c.get("/readyz").status_code == 200, 10, "warm again")
    # two grounding replicas: two requests at once, one through each
    assert (extra.served, stack.worker("grounding-a").served, stack.worker("idm-a").served) == (1, 2, 3)
    extra.stop()
    stack.workers.remove(extra)
    wait_for(lambda: c.get("/readyz").status_code == 200, 10, "ready without it")


def test_act_json_and_msgpack(stack):
    c = stack.client
    r = c.post("/act", json=json_body(robot_id="r1"))
    assert r.status_code == 200, r.text
    chunk = ActionChunk.from_json_dict(r.json()).validate_for("aloha")
    assert chunk.actions.shape == (52, 14) and chunk.sparse_actions.shape == (2, 14)
    assert chunk.model == "geact-debug" and chunk.robot_id == "r1" and chunk.execute_n == 30
    for k in ("grounding", "encode", "plan", "idm", "plan.hop", "idm.queue", "parse", "total"):
        assert k in chunk.timing_ms, chunk.timing_ms
    r = c.post("/act", content=packb(msgpack_doc()), headers={"content-type": "application/msgpack",
                                                             "accept": "application/msgpack"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/msgpack"
    assert ActionChunk.unpackb(r.content).validate_for("aloha").actions.dtype == np.float32


def test_return_future_frames_follow_the_chunk(stack):
    """The chunk comes back without its frames (they never delay the actions); GET
    /futures/{chunk_id} and the robot's futures key carry them; every wrong fetch is named."""
    c = stack.client
    with open_session(ZenohSettings(connect=(stack.ep,))) as robot:
        sub = robot.declare_subscriber(futures_key("fr1"), zenoh.handlers.FifoChannel(4))
        time.sleep(0.3)
        r = c.post("/act", json=json_body(robot_id="fr1", return_future=True))
        assert r.status_code == 200 and "future_frames" not in r.json()
        chunk_id = r.json()["chunk_id"]
        assert "decode" not in r.json()["timing_ms"]  # the chunk did not wait for the decode
        got = c.get(f"/futures/{chunk_id}")
        assert got.status_code == 200, got.text
        doc = got.json()
        assert doc["chunk_id"] == chunk_id and doc["robot_id"] == "fr1" and doc["timing_ms"]["decode"] > 0
        frames = doc["frames"]
        assert set(frames) == {"top", "left_wrist", "right_wrist"} and all(len(v) == 6 for v in frames.values())
        from services.gateway.images import decode_image
        assert decode_image(frames["top"][0], "f").shape == (256, 384, 3)
        published = PredictedFrames.unpackb(sub.handler.recv().payload.to_bytes())  # raw uint8, not PNG
        assert published.chunk_id == chunk_id and published.frames["top"][5].shape == (256, 384, 3)
    mp = c.get(f"/futures/{chunk_id}", headers={"accept": "application/msgpack"})
    assert PredictedFrames.unpackb(mp.content).frames["top"][5][:8] == b"\x89PNG\r\n\x1a\n"
    missing = c.get("/futures/no-such-chunk")
    assert missing.status_code == 404 and missing.json()["error"]["field"] == "chunk_id"
    bad = c.get(f"/futures/{chunk_id}?wait_s=99")
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "wait_s"
    plain = c.post("/act", json=json_body()).json()["chunk_id"]  # not asked: nothing kept
    assert c.get(f"/futures/{plain}").status_code == 404


def test_http_client_fetches_the_frames(stack):
    from geact_proto.client import HttpPolicyClient

    base = str(stack.client.base_url)
    obs = Observation(embodiment="aloha", instruction="pick the cube",
                      images={v: frame(i) for i, v in enumerate(("top", "left_wrist", "right_wrist"))},
                      state=np.zeros(14, np.float32))
    client = HttpPolicyClient(base)
    client._client.close()
    client._client = stack.client  # TestClient speaks httpx's API: the same client code, in process
    chunk = client.act(obs, return_future=True)
    frames = client.futures(chunk.chunk_id).frames
    assert chunk.future_frames is None and frames["left_wrist"][0].shape == (256, 384, 3)
    assert frames["left_wrist"][0].dtype == np.uint8


def test_worker_side_validation_reaches_client(stack):
    # Within the 1000-char wire cap but over the debug VLM's 192-token window: the grounding
    # worker refuses it and the envelope travels back, naming field and stage.
    r = stack.client.post("/act", json=json_body(instruction=" ".join(["x"] * 450)))
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == "instruction" and err["stage"] == "grounding" and "tokens" in err["expected"], err


def test_act_with_an_execution_state(stack):
    """The robot's chunk in flight (real-time chunking) is an optional /act field: documented in the
    OpenAPI, served (the console shows what was frozen), and a wrong value is a 422 naming it."""
    c = stack.client
    prev = [[0.01 * i] * 14 for i in range(22)]
    r = c.post("/act", json=json_body(robot_id="rtc1", execution={"remaining_actions": prev, "delay_steps": 3,
                                                                  "prev_chunk_id": "c0"}))
    assert r.status_code == 200, r.text
    assert ActionChunk.from_json_dict(r.json()).validate_for("aloha").actions.shape == (52, 14)
    robots = {e["robot_id"]: e for e in c.get("/console/state").json()["robots"]}
    assert robots["rtc1"]["execution"] == {"frozen": 3, "remaining": 22, "guided": 22, "max_guidance": 5.0,
                                           "prev_chunk_id": "c0", "jacobian": "vjp"}
    for execution, field in (({"remaining_actions": prev, "delay_steps": 23}, "execution.delay_steps"),
                             ({"remaining_actions": [[0.0] * 7], "delay_steps": 0}, "execution.remaining_actions"),
                             ({"delay_steps": 0}, "execution.remaining_actions"),
                             ({"remaining_actions": prev, "delay_steps": 1, "beta": 5}, "execution.beta"),
                             ({"remaining_actions": prev, "delay_steps": 1, "jacobian": "exact"}, "execution.jacobian"),
                             ([1, 2], "execution")):
        r = c.post("/act", json=json_body(execution=execution))
        assert r.status_code == 422 and r.json()["error"]["field"] == field, (execution, r.text)
    schema = c.get("/openapi.json").json()["paths"]["/act"]["post"]["requestBody"]["content"]
    props = schema["application/json"]["schema"]["properties"]["execution"]["properties"]
    assert {"remaining_actions", "delay_steps", "max_guidance", "execution_horizon", "prev_chunk_id",
            "jacobian"} == set(props)


def _idm_batches(client) -> tuple[float, float]:
    """geact_batch_size{stage="idm"}'s (count, sum): the gateway observes, per IDM reply, the size of
    the batch the worker computed it in (the reply's attachment)."""
    lines = client.get("/metrics").text.splitlines()

    def value(name: str) -> float:
        return next(float(x.split()[-1]) for x in lines if x.startswith(f'{name}{{stage="idm"}}'))

    return value("geact_batch_size_count"), value("geact_batch_size_sum")


def test_concurrent_robots_get_their_own_chunks_batched(stack):
    c = stack.client
    c.post("/act", json=json_body())  # so that the idm histogram exists before the count
    idm = stack.worker("idm-a")
    # Hold a lone IDM request up to 1 s so that the four meet whatever their upstream hops took (the
    # stack's 5 ms would leave it to chance); max_batch 4 releases them as soon as all four are in.
    idm.batcher.settings = BatchSettings(4, 1000.0)
    before = _idm_batches(c)
    try:
        with ThreadPoolExecutor(4) as ex:
            rs = list(ex.map(lambda i: c.post("/act", json=json_body(robot_id=f"robot{i}")), range(4)))
    finally:
        idm.batcher.settings = stack.batch
    assert [r.status_code for r in rs] == [200] * 4
    assert [r.json()["robot_id"] for r in rs] == [f"robot{i}" for i in range(4)]  # each its own reply
    assert len({r.json()["chunk_id"] for r in rs}) == 4
    replies, sizes = (a - b for a, b in zip(_idm_batches(c), before, strict=True))
    assert (replies, sizes) == (4, 16), f"4 IDM replies from batches of mean size {sizes / replies:g}, not one of 4"


def test_action_topic_and_zenoh_native_observation(stack):
    with open_session(ZenohSettings(connect=(stack.ep,))) as robot:
        sub = robot.declare_subscriber(action_key("zrobot"), zenoh.handlers.FifoChannel(16))
        time.sleep(0.3)
        r = stack.client.post("/act", json=json_body(robot_id="zrobot"))
        assert r.status_code == 200
        s = sub.handler.recv()
        published = ActionChunk.unpackb(s.payload.to_bytes())
        assert published.chunk_id == r.json()["chunk_id"] and published.future_frames is None
        # No HTTP: put an observation, get a chunk on the action key.
        obs = Observation(embodiment="aloha", instruction="stack the cups",
                          images={v: frame(i) for i, v in enumerate(("top", "left_wrist", "right_wrist"))},
                          state=np.zeros(14, np.float32))
        robot.put(observation_key("zrobot"), obs.packb())
        chunk = ActionChunk.unpackb(sub.handler.recv().payload.to_bytes())
        assert chunk.robot_id == "zrobot" and chunk.actions.shape == (52, 14)
        # A bad observation gets a WireError naming the field on the same key.
        robot.put(observation_key("zrobot"), packb(dict(msgpack_doc(), state=np.zeros(3, np.float32))))
        err = WireError.unpackb(sub.handler.recv().payload.to_bytes())
        assert err.error.field == "state"
        sub.undeclare()


def test_replicas_failover_and_recovery(stack):
    c = stack.client
    extra = stack.add_worker("idm", "idm-b")
    wait_for(lambda: len(c.get("/readyz").json()["workers"]["idm"]) == 2, 5, "second idm replica")
    stack.worker("idm-a").stop()  # idm-a leaves: idm-b serves
    assert c.post("/act", json=json_body()).status_code == 200
    extra.stop()  # no idm at all: 503 naming idm, at once
    t0 = time.monotonic()
    r = c.post("/act", json=json_body())
    assert r.status_code == 503 and r.json()["error"]["stage"] == "idm" and time.monotonic() - t0 < 6.0
    assert c.get("/readyz").json()["missing"] == ["idm"]
    stack.add_worker("idm", "idm-c")  # comes back: served again, nothing restarted
    wait_for(lambda: c.get("/readyz").status_code == 200, 5, "idm back")
    assert c.post("/act", json=json_body()).status_code == 200


def test_health_and_graceful_stop_finishes_in_flight(stack):
    import msgpack

    from geact_proto import EncodeRequest, EncodeResult

    from services.zrpc import health_key, query, replica_key

    cm = open_session(ZenohSettings(connect=(stack.ep,)))
    session = cm.__enter__()
    try:
        # A long batching hold keeps the request queued inside the worker when stop() starts.
        w = Worker(WorkerSettings(kind="svp", preset="debug", worker_id="svp-drain", batch=BatchSettings(8, 400.0)),
                   policy=stack.policy).start(session)
        # Peers do not route for other peers: query from the worker's own session (local delivery).
        client = session
        if True:
            wait_for(lambda: "svp-drain" in stack.client.get("/readyz").json()["workers"]["encode"], 5, "svp-drain")
            health = msgpack.unpackb(query(client, health_key("svp-drain"), b"", timeout_s=2, stage="health").payload)
            assert health["stages"] == ["encode", "plan", "decode"] and health["model"] == "geact-debug"
            out = []
            req = EncodeRequest(images=np.stack([frame(i) for i in range(3)]))
            t = threading.Thread(target=lambda: out.append(query(client, replica_key("encode", "svp-drain"),
                                                                 req.packb(), timeout_s=10, stage="encode")))
            t.start()
            time.sleep(0.2)
            w.stop()  # in flight: must still be answered, with a result
            t.join(10)
            assert EncodeResult.unpackb(out[0].payload).latents.shape[:2] == (3, 1)
            assert out[0].meta["worker"] == "svp-drain"
    finally:
        cm.__exit__(None, None, None)


def test_zenoh_policy_client(stack):
    """geact_proto's ZenohPolicyClient (what `robot_client simulate --zenoh` uses) gets a chunk
    without HTTP, and a typed error for a bad observation."""
    from geact_proto import ValidationFailure
    from geact_proto.client import ZenohPolicyClient

    obs = Observation(embodiment="aloha", instruction="stack the cups",
                      images={v: frame(i) for i, v in enumerate(("top", "left_wrist", "right_wrist"))},
                      state=np.zeros(14, np.float32))
    with ZenohPolicyClient(stack.ep, timeout=10.0, robot_id="zclient") as client:
        chunk = client.act(obs)
        assert chunk.robot_id == "zclient" and chunk.actions.shape == (52, 14)
        too_long = obs.model_copy(update={"instruction": "pick " * 190})
        with pytest.raises(ValidationFailure) as e:
            client.act(too_long)
        assert e.value.field == "instruction"


def test_robot_client_simulate_over_zenoh(stack):
    """The simulated robot's remote loop over Zenoh only (robot_client simulate --zenoh)."""
    from robot_client.control.run import RunConfig, run

    summary = run(RunConfig(task="pick-red-cube-left", policy="remote", zenoh=stack.ep, episodes=1,
                            timeout_s=20.0))
    (ep,) = summary["per_episode"]
    assert ep["calls"] >= 2 and not ep.get("error") and ep["rejected_chunks"] == 0, ep


def test_console_sees_each_transport(stack):
    """Gateway.act records every path (HTTP JSON with futures, Zenoh-native) into the console,
    with the HTTP parse time, and the frame URLs serve the request's own views."""
    c = stack.client
    r = c.post("/act", json=json_body(robot_id="con-http", return_future=True))
    assert r.status_code == 200
    assert c.get(f"/futures/{r.json()['chunk_id']}").status_code == 200  # decoded: the console has them too
    with open_session(ZenohSettings(connect=(stack.ep,))) as robot:
        sub = robot.declare_subscriber(action_key("con-zenoh"), zenoh.handlers.FifoChannel(4))
        time.sleep(0.3)
        robot.put(observation_key("con-zenoh"), packb(msgpack_doc(robot_id="con-zenoh")))
        sub.handler.recv()
        sub.undeclare()
    robots = {x["robot_id"]: x for x in c.get("/console/state").json()["robots"]}
    http, zen = robots["con-http"], robots["con-zenoh"]
    assert http["future"] == {"top": 6, "left_wrist": 6, "right_wrist": 6} and zen["future"] is None
    assert "parse" in http["timing"]["rows"] and "parse" not in zen["timing"]["rows"]
    assert http["timing"]["total"] > 0 and http["stats"]["n"] == 1
    img = c.get(f"/console/frames/con-http/{http['seq']}/future/top/0.jpg")
    assert img.status_code == 200 and img.content[:3] == b"\xff\xd8\xff"
