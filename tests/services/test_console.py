"""GET /console without a browser: the store's bounds and laziness, the timing waterfall, auth
(bearer, ?token= -> cookie), the event stream and the frame URLs. No workers run: requests are
recorded into the store directly, as Gateway.act does. The browser test is test_console_browser.py."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from geact_proto import ActionChunk, Observation
from geact_proto.zconfig import ZenohSettings

from services.gateway import GatewaySettings, create_app
from services.gateway.console import store as store_module
from services.gateway.console.routes import COOKIE, cookie_value
from services.gateway.console.store import ConsoleStore, waterfall
from services.launcher import free_port
from tests.fixtures.bodies import VIEWS, frame
from tests.fixtures.network import endpoint

TOKEN = "console-test-token"
TIMING = {"grounding": 10.0, "grounding.queue": 1.0, "grounding.hop": 0.5, "encode": 20.0, "encode.queue": 0.0,
          "encode.hop": 1.0, "plan": 5.0, "plan.queue": 0.0, "plan.hop": 0.5, "idm": 8.0, "idm.queue": 0.5,
          "idm.hop": 0.5, "decode": 30.0, "decode.queue": 0.0, "decode.hop": 2.0, "parse": 2.0, "total": 60.0}


def _obs(robot: str = "r1", seed: int = 0) -> Observation:
    return Observation(embodiment="aloha", instruction="pick up the red cube", state=np.zeros(14, np.float32),
                       images={v: frame(seed + i) for i, v in enumerate(VIEWS)}, robot_id=robot)


def _chunk(robot: str = "r1") -> ActionChunk:
    actions = np.sin(np.linspace(0, 3, 52 * 14)).reshape(52, 14).astype(np.float32)
    return ActionChunk(actions=actions, sparse_actions=np.zeros((2, 14), np.float32), timing_ms=TIMING,
                       model="geact-debug", robot_id=robot)


def _future(seed: int = 0) -> dict:
    return {v: [frame(seed + 10 * i + k) for k in range(6)] for i, v in enumerate(VIEWS)}


# --------------------------------------------------------------------------- the store

def test_record_keeps_references_and_encodes_lazily():
    store = ConsoleStore()
    obs, future = _obs(), _future()
    store.record(obs, _chunk(), future, TIMING)
    e = store.entry("r1")
    assert e.views["top"] is obs.images["top"] and e.future is future  # no copies
    assert e.jpeg == {}  # nothing encoded on the request path
    jpg = store.image("r1", e.seq, "view", "top")
    assert jpg[:3] == b"\xff\xd8\xff" and store.image("r1", e.seq, "view", "top") is jpg  # cached
    thumb = store.image("r1", e.seq, "future", "left_wrist", 5)
    import io

    from PIL import Image
    assert Image.open(io.BytesIO(thumb)).size == (192, 128)
    assert store.image("r1", e.seq + 1, "view", "top") is None  # a stale or future seq
    assert store.image("r1", e.seq, "future", "top", 6) is None and store.image("r1", e.seq, "view", "front") is None


def test_record_is_cheap(monkeypatch):
    """The request pays references and one sample; 18 predicted frames change nothing. Checked by
    what record does, not how long it takes (that is a benchmark's, on a quiet machine): it never
    encodes, copies no image, and keeps one bounded sample per call."""
    def no_encoding(*_):
        raise AssertionError("record encoded an image on the request path")

    monkeypatch.setattr(store_module, "_jpeg", no_encoding)
    store = ConsoleStore(max_samples=50)
    obs, chunk, future = _obs(), _chunk(), _future()
    for _ in range(200):
        store.record(obs, chunk, future, TIMING)
    e = store.entry("r1")
    assert e.jpeg == {} and e.future is future and e.actions is chunk.actions
    assert all(e.views[v] is obs.images[v] for v in VIEWS)
    assert store.stats("r1")["n"] == 50  # the samples stay bounded however many requests come


class Clock:
    """The store's clock, moved by the test: a window that slides only when told to."""

    def __init__(self):
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    @staticmethod
    def time() -> float:
        return time.time()


def test_store_bounds_robots_and_window(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(store_module, "time", clock)  # a stall of this process cannot slide the window
    store = ConsoleStore(max_robots=3, window_s=0.3, max_samples=5)
    for i in range(5):
        store.record(_obs(f"r{i}"), _chunk(f"r{i}"), None, TIMING)
    assert store.robots() == ["r2", "r3", "r4"]  # least recently updated evicted first
    store.record(_obs("r2"), _chunk("r2"), None, TIMING)
    assert store.robots() == ["r3", "r4", "r2"]
    for _ in range(10):
        store.record(_obs("r2"), _chunk("r2"), None, TIMING)
    assert store.stats("r2")["n"] == 5  # max_samples
    clock.now += 0.29
    assert store.stats("r2")["n"] == 5  # still inside the window
    clock.now += 0.02
    assert store.stats("r2")["n"] == 0  # the window slid past every sample
    store.record(_obs("r2"), _chunk("r2"), None, dict(TIMING, total=100.0))
    assert store.stats("r2")["stages"]["total"] == {"p50": 100.0, "p90": 100.0, "n": 1}


def test_waterfall_follows_the_pipeline():
    w = waterfall(TIMING)
    rows = w["rows"]
    assert rows["parse"]["start"] == 0 and rows["grounding"]["start"] == rows["encode"]["start"] == 2.0
    assert rows["encode"]["ms"] == 21.0 and rows["plan"]["start"] == 2.0 + 21.0  # after the slower of the two
    assert rows["idm"]["start"] == rows["decode"]["start"] == 23.0 + 5.5
    assert w["total"] == 60.5  # never shorter than the stages it contains (28.5 + 32)
    assert set(waterfall({"plan": 1.0, "total": 2.0})["rows"]) == {"plan"}


def test_snapshot_document():
    store = ConsoleStore()
    store.record(_obs("a"), _chunk("a"), _future(), TIMING)
    store.record(_obs("b"), _chunk("b"), None, TIMING)
    doc = store.snapshot({"idm": [{"id": "idm-1", "inflight": 0, "suspect": False}]})
    assert [r["robot_id"] for r in doc["robots"]] == ["b", "a"]  # most recent first
    b, a = doc["robots"]
    assert b["future"] is None and a["future"] == {v: 6 for v in VIEWS}
    assert len(a["actions"]) == 52 and len(a["actions"][0]) == 14 and a["execute_n"] == 30
    assert a["joint_names"][0] == "left_waist" and a["stats"]["stages"]["idm"]["p50"] == 9.0
    json.dumps(doc)  # what the event stream sends


# --------------------------------------------------------------------------- routes

@pytest.fixture(scope="module")
def app_client():
    settings = GatewaySettings(zenoh=ZenohSettings(listen=(endpoint(free_port()),)), api_token=TOKEN)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


AUTH = {"authorization": f"Bearer {TOKEN}"}


def test_console_needs_the_token(app_client):
    c = app_client
    for path in ("/console", "/console/state", "/console/events?once=1", "/console/frames/r1/1/view/top/0.jpg"):
        r = c.get(path)
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthenticated", (path, r.text)
    assert c.get("/console", headers={"authorization": "Bearer nope"}).status_code == 401
    assert c.get("/console?token=nope", follow_redirects=False).status_code == 401
    r = c.get("/console", headers={"accept": "text/html,application/xhtml+xml"})  # a browser: a page that says how
    assert r.status_code == 401 and "/console?token=" in r.text and r.headers["content-type"].startswith("text/html")
    assert c.get("/console/static/console.js").status_code == 200  # code and style hold no data: open
    r = c.get("/console", headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in r.headers["content-security-policy"]
    assert '<script type="module" src="/console/static/console.js">' in r.text


def test_console_token_becomes_a_cookie():
    settings = GatewaySettings(zenoh=ZenohSettings(listen=(endpoint(free_port()),)), api_token=TOKEN)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        r = c.get(f"/console?token={TOKEN}", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/console"
        cookie = r.headers["set-cookie"]
        assert cookie.startswith(f"{COOKIE}={cookie_value(TOKEN)}") and TOKEN not in cookie
        assert "HttpOnly" in cookie and "samesite=strict" in cookie.lower() and "Path=/console" in cookie
        assert c.get("/console").status_code == 200  # the client kept the cookie
        assert c.get("/console/static/console.css").headers["content-type"].startswith("text/css")
        assert c.get("/act").status_code in (401, 405)  # the cookie is for the console only
        assert c.post("/act", json={}).status_code == 401


def test_console_state_events_and_frames(app_client):
    c = app_client
    gw = c.app.state.gateway
    gw.console.record(_obs("cam"), _chunk("cam"), _future(), TIMING)
    doc = c.get("/console/state", headers=AUTH).json()
    (robot,) = [r for r in doc["robots"] if r["robot_id"] == "cam"]
    assert set(doc["workers"]) == {"grounding", "encode", "plan", "idm", "decode"}
    with c.stream("GET", "/console/events?once=1", headers=AUTH) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        text = "".join(r.iter_text())
    events = [blk for blk in text.split("\n\n") if blk.startswith("event: state")]
    assert len(events) == 1
    sent = json.loads(events[0].split("data: ", 1)[1])
    assert sent["robots"][0]["seq"] == robot["seq"]
    seq = robot["seq"]
    r = c.get(f"/console/frames/cam/{seq}/view/top/0.jpg", headers=AUTH)
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content[:3] == b"\xff\xd8\xff"
    assert c.get(f"/console/frames/cam/{seq}/future/right_wrist/5.jpg", headers=AUTH).status_code == 200
    assert c.get(f"/console/frames/cam/{seq - 1}/view/top/0.jpg", headers=AUTH).status_code == 404
    assert c.get(f"/console/frames/cam/{seq}/other/top/0.jpg", headers=AUTH).status_code == 422
    assert c.get("/console/frames/bad%20id/1/view/top/0.jpg", headers=AUTH).status_code == 422
    assert c.get("/console/static/secret.py", headers=AUTH).status_code == 404


def test_console_off():
    settings = GatewaySettings(zenoh=ZenohSettings(listen=(endpoint(free_port()),)), console_robots=0)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        assert c.app.state.gateway.console is None
        assert c.get("/console").status_code == 404 and c.get("/console/state").status_code == 404
