"""Fast unit tests: Zenoh config, query failure modes, batching, image decoding, CLI wiring."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from geact_proto import StageTimeout, StageUnavailable, ValidationFailure
from geact_proto.zconfig import ZenohSettings, build_config, config_dict, open_session

from services.batching import Batcher, BatchSettings, Pending
from services.gateway.images import decode_image, encode_png
from services.launcher import ServeSettings, Stack, free_port, parse_replicas, parse_threads
from services.zrpc import query, replica_key
from tests.fixtures.bodies import b64, encoded, frame
from tests.fixtures.network import endpoint, wait_for

HANG_S = 60.0  # deadlines that only a hang reaches

# --------------------------------------------------------------------------- zenoh config

def test_config_is_explicit_peer_without_scouting():
    d = config_dict(ZenohSettings(listen=("tcp/127.0.0.1:7447",)))
    assert d["mode"] == "peer" and d["scouting/multicast/enabled"] is False and d["scouting/gossip/enabled"] is False
    assert d["listen/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert d["transport/shared_memory/transport_optimization/pool_size"] >= 128 * 1024 * 1024
    d = config_dict(ZenohSettings(connect=("tcp/127.0.0.1:7447",)))
    assert d["connect/timeout_ms"] == -1 and d["connect/exit_on_failure"] is False  # retry in background
    build_config(ZenohSettings(mode="router", listen=("tcp/127.0.0.1:7447",)))  # accepted by zenoh


@pytest.mark.parametrize("kw", [dict(mode="mesh"), dict(listen=("7447",)), dict(mode="client")])
def test_config_rejects_bad_settings(kw):
    with pytest.raises(ValueError):
        ZenohSettings(**kw)


def test_query_failure_modes_are_typed():
    import zenoh

    ep = endpoint(free_port())
    with open_session(ZenohSettings(listen=(ep,))) as a, open_session(ZenohSettings(connect=(ep,))) as b:
        # Zero replies raise StageUnavailable only before 90% of the timeout (services/zrpc.py), so
        # with a 60 s timeout the type alone shows it answered at once instead of waiting it out.
        with pytest.raises(StageUnavailable, match="no live worker"):  # zero replies: nobody serves it
            query(a, "geact/v1/stages/idm", b"x", timeout_s=HANG_S, stage="idm")
        q = b.declare_queryable("geact/v1/stages/plan", zenoh.handlers.FifoChannel(8))
        held = []
        threading.Thread(target=lambda: held.append(q.handler.recv()), daemon=True).start()
        # `a` must know the queryable, or the query below gets zero replies (StageUnavailable).
        querier = a.declare_querier("geact/v1/stages/plan")
        wait_for(lambda: querier.matching_status.matching, HANG_S, "session a to see the plan queryable", 0.01)
        querier.undeclare()
        pool = ThreadPoolExecutor(1)
        t0 = time.monotonic()
        try:
            with pytest.raises(StageTimeout) as e:  # a silent worker: timeout, naming the stage
                # result(HANG_S) catches a query that never gives up on the silent worker.
                pool.submit(query, a, "geact/v1/stages/plan", b"x", timeout_s=0.5, stage="plan").result(HANG_S)
        finally:
            for h in held:  # finalizes the query, should it still wait
                h.drop()
            pool.shutdown(wait=False)
        # A lower bound only (load makes it later, never earlier): it did wait for the worker.
        assert e.value.envelope.stage == "plan" and time.monotonic() - t0 >= 0.4
        q.undeclare()
    assert replica_key("idm", "w1") == "geact/v1/stages/idm/w1"


def test_zenoh_client_is_refused_at_once_without_a_gateway():
    """Pub/sub cannot refuse: the client checks that someone subscribes to its observation key
    before it puts, so a robot learns in ~1 s that no gateway listens instead of waiting out its
    timeout (and knows nothing was sent)."""
    from geact_proto import Observation
    from geact_proto.client import ServerUnreachable, ZenohPolicyClient

    ep = endpoint(free_port())
    obs = Observation(embodiment="aloha", instruction="stack the cups", state=np.zeros(14, np.float32),
                      images={v: frame(i) for i, v in enumerate(("top", "left_wrist", "right_wrist"))})
    with open_session(ZenohSettings(listen=(ep,))):  # a peer is there, but no gateway subscribes
        with ZenohPolicyClient(ep, timeout=HANG_S, robot_id="lonely") as client:
            # Waiting out the timeout would raise StageTimeout (or, sent, "left before answering"):
            # "no gateway subscribes" with sent=False is the refusal before the put.
            with pytest.raises(ServerUnreachable, match="no gateway subscribes") as e:
                client.act(obs)
            assert e.value.sent is False and e.value.envelope.stage == "gateway"


# --------------------------------------------------------------------------- batching

def test_batcher_groups_compatible_requests_fifo():
    b = Batcher(BatchSettings(max_batch=3, max_wait_ms=0))
    for i, (stage, key) in enumerate([("plan", "x"), ("idm", "x"), ("plan", "x"), ("plan", "s1"), ("plan", "x"),
                                      ("plan", "x")]):
        b.put(Pending(stage, key, i, None))
    assert [p.request for p in b.next_batch()] == [0, 2, 4]  # oldest first, same group, max 3
    assert [p.request for p in b.next_batch()] == [1]
    assert [p.request for p in b.next_batch()] == [3]  # a seeded plan runs alone
    b.close()
    assert [p.request for p in b.next_batch()] == [5]  # close drains
    assert b.next_batch() is None


def test_a_newer_request_supersedes_the_queued_one_of_its_key():
    b = Batcher(BatchSettings(max_batch=8, max_wait_ms=0))
    assert b.put(Pending("decode", "batch", 0, None, supersede="r1")) == []
    assert b.put(Pending("decode", "batch", 1, None, supersede="r2")) == []
    assert b.put(Pending("decode", "batch", 2, None)) == []  # no key: replaces nothing, never replaced
    gone = b.put(Pending("decode", "batch", 3, None, supersede="r1"))
    assert [p.request for p in gone] == [0]
    assert [p.request for p in b.put(Pending("encode", "batch", 4, None, supersede="r2"))] == []  # another stage
    assert [p.request for p in b.next_batch()] == [1, 2, 3]
    assert [p.request for p in b.put(Pending("decode", "batch", 5, None, supersede="r1"))] == []  # 3 was taken


def test_batcher_waits_for_followers():
    # The longest hold the setting allows, and a batch that is full with one follower: next_batch
    # returns as soon as the follower lands, so only a 1 s stall of this process could miss it.
    b = Batcher(BatchSettings(max_batch=2, max_wait_ms=1000))
    b.put(Pending("plan", "x", 0, None))
    with ThreadPoolExecutor(1) as pool:
        got = pool.submit(b.next_batch)
        wait_for(lambda: len(b) == 0, HANG_S, "the batcher to take the first request", 0.001)
        b.put(Pending("plan", "x", 1, None))  # a follower: it arrives while the first is held
        assert [p.request for p in got.result(HANG_S)] == [0, 1]


# --------------------------------------------------------------------------- images

@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_decode_base64_and_bytes(fmt):
    img = frame(3)
    out = decode_image(b64(img, fmt), "images.top")
    assert out.dtype == np.uint8 and out.shape == (256, 384, 3)
    if fmt == "PNG":
        assert np.array_equal(out, img)  # lossless
        assert np.array_equal(decode_image("data:image/png;base64," + b64(img), "images.top"), img)
    assert decode_image(encoded(img, fmt), "images.top").shape == (256, 384, 3)
    arr = np.zeros((4, 4), np.float32)
    assert decode_image(arr, "images.top") is arr  # arrays are checked by Observation


@pytest.mark.parametrize("value, received", [
    ("%%%not-base64%%%", "not valid base64"),
    (b"GIF89a....", "neither JPEG nor PNG"),
    (encoded(frame(1), "JPEG")[:200], "do not decode"),
    (b64(frame(1, (2049, 4, 3))), "2049x4"),  # any size up to 2048 a side is letterboxed; past it, refused
    (12, "int"),
])
def test_decode_errors_name_the_view(value, received):
    with pytest.raises(ValidationFailure) as e:
        decode_image(value, "images.top")
    assert e.value.field == "images.top" and received in e.value.envelope.received


def test_png_round_trip():
    img = frame(5)
    assert np.array_equal(decode_image(encode_png(img), "x"), img)


# --------------------------------------------------------------------------- CLI

def test_replicas_parse_and_register():
    import typer
    from typer.testing import CliRunner

    from services.cli import register

    assert parse_replicas("svp=2") == {"grounding": 1, "svp": 2, "idm": 1}
    with pytest.raises(ValueError, match="--replicas"):
        parse_replicas("dit=2")
    app = typer.Typer()
    register(app)
    res = CliRunner().invoke(app, ["--help"])
    assert res.exit_code == 0 and all(c in res.output for c in ("serve", "worker", "gateway"))
    res = CliRunner().invoke(app, ["worker", "idm"])  # neither --preset nor --checkpoint
    assert res.exit_code != 0


def test_torch_threads_per_worker_kind():
    """--torch-threads: N for every kind, kind=N for that kind (the rest 1); each worker's command line
    carries its own kind's count."""
    assert parse_threads("") == ServeSettings(preset="debug").torch_threads == {"grounding": 1, "svp": 1, "idm": 1}
    assert parse_threads("3") == {"grounding": 3, "svp": 3, "idm": 3}
    assert parse_threads("svp=2, idm=4") == {"grounding": 1, "svp": 2, "idm": 4}
    for bad in ("0", "auto", "dit=2", "svp=0", "svp=two"):
        with pytest.raises(ValueError, match="--torch-threads"):
            parse_threads(bad)
    assert ServeSettings(preset="debug", torch_threads=2).torch_threads == {"grounding": 2, "svp": 2, "idm": 2}
    stack = Stack(ServeSettings(preset="debug", torch_threads=parse_threads("grounding=1,svp=3,idm=2")))
    got = {name: w.torch_threads for name, w in stack.child_settings if name != "gateway"}
    assert got == {"grounding-0": 1, "svp-0": 3, "idm-0": 2}


class _Query:
    """A zenoh.Query stand-in for Worker._receive: the request's bytes; replies kept by name."""

    def __init__(self, req, name: str = "q", replies: dict | None = None):
        self.name, self.key_expr, self.replies = name, "k", replies if replies is not None else {}
        self.payload = type("P", (), {"to_bytes": lambda _s: req.packb()})()

    def reply(self, _key, payload, attachment=None):
        self.replies[self.name] = payload

    def drop(self):
        pass


class _Channel:
    """A FifoChannel stand-in: these queries, then closed (recv raises, as after undeclare)."""

    def __init__(self, items):
        self.items = list(items)

    def recv(self):
        if not self.items:
            raise RuntimeError("closed")
        return self.items.pop(0)


def test_a_decode_goes_to_the_side_queue_even_when_that_queue_is_empty(debug_policy):
    """The svp worker's decodes (off the action path) have their own queue and compute thread. The
    routing once tested the side Batcher's truthiness, and an empty Batcher (it has __len__) is falsy,
    so every decode landed in the action path's queue and the next call's encode waited behind it
    (~330 ms, benchmarks/latency.py)."""
    from geact_proto import DecodeRequest, EncodeRequest, Stage

    from services.worker import Worker, WorkerSettings

    w = Worker(WorkerSettings(kind="svp", preset="debug", worker_id="q"), policy=debug_policy)
    cfg = debug_policy.cfg.coae
    lat = np.zeros((1, 3, 6, cfg.tokens_per_frame, cfg.latent_channels), np.float32)
    w._receive(_Channel([_Query(DecodeRequest(latents=lat))]), Stage.DECODE)
    assert (len(w.side_batcher), len(w.batcher)) == (1, 0)
    w._receive(_Channel([_Query(EncodeRequest(images=np.zeros((3, 256, 384, 3), np.uint8)))]), Stage.ENCODE)
    assert (len(w.side_batcher), len(w.batcher)) == (1, 1)


def test_a_robots_newer_decode_replaces_its_queued_one_which_is_answered(debug_policy):
    """Back to back with futures the decodes (~0.5 s of a core at nice 19) fall behind; a robot's newer
    decode replaces its older one still queued, and the older query gets a not_found reply (GET
    /futures of that chunk says so) instead of waiting or being dropped."""
    from geact_proto import DecodeRequest, Stage, unpackb

    from services.worker import Worker, WorkerSettings

    w = Worker(WorkerSettings(kind="svp", preset="debug", worker_id="q"), policy=debug_policy)
    cfg = debug_policy.cfg.coae
    replies = {}
    lat = np.zeros((1, 3, 6, cfg.tokens_per_frame, cfg.latent_channels), np.float32)
    w._receive(_Channel([_Query(DecodeRequest(latents=lat, robot_id=r), n, replies)
                         for n, r in (("a1", "a"), ("b1", "b"), ("anon", None), ("a2", "a"))]), Stage.DECODE)
    assert [p.request.robot_id for p in w.side_batcher._items] == ["b", None, "a"]
    assert list(replies) == ["a1"]
    env = unpackb(replies["a1"])["error"]
    assert env["code"] == "not_found" and "superseded" in env["message"] and env["stage"] == "decode", env
