"""The control loop against a stand-in server process: chunks flow, bad chunks are never applied,
a dead server leaves the arm holding position with a clear message."""

from __future__ import annotations

import json

import av
import numpy as np
from typer.testing import CliRunner

from geact_proto.client import HttpPolicyClient

from robot_client.cli import app
from robot_client.control.loop import LoopConfig, SimLoop
from robot_client.control.policy import RemotePolicy
from robot_client.control.run import RunConfig, run
from robot_client.sim.env import SimEnv
from robot_client.sim.robot import HOME
from robot_client.tasks import get_task


def _loop(url: str, cfg: LoopConfig = LoopConfig(), steps: int = 70, retries: int = 0):
    ep = get_task("pick-red-cube-left").episode(0)
    env = SimEnv(ep.scene)
    client = HttpPolicyClient(url, timeout=2, retries=retries, robot_id="sim")
    loop = SimLoop(env, RemotePolicy(client), lambda _: ep.goal, cfg)
    try:
        res = loop.run(ep, max_steps=steps)
    finally:
        loop.close()
        client.close()
    return res, env


def test_remote_loop_sync_and_async(standin):
    url = standin("ok")
    for cfg in (LoopConfig(), LoopConfig(async_mode=True)):
        res, env = _loop(url, cfg)
        assert res.calls >= 2 and res.rejected_chunks == 0 and res.failed_calls == 0
        assert len(res.latencies_ms) == res.calls
        # The stand-in holds the current joints, so the robot stays at home.
        np.testing.assert_allclose(env.state()[:6], HOME[:6], atol=0.02)


def test_wrong_shape_chunk_is_never_applied(standin):
    res, env = _loop(standin("wrong-shape"), LoopConfig(max_failures=3, hold_steps=5))
    assert res.rejected_chunks >= 3 and res.calls >= 3
    assert res.error and "in a row" in res.error
    assert any("aloha" in m for m in res.extra["messages"])
    # A 16-dof zero chunk applied would have moved the arms to zero; they held at home instead.
    np.testing.assert_allclose(env.state()[:6], HOME[:6], atol=0.02)


def test_dead_server_holds_position(dead_url):
    res, env = _loop(dead_url, LoopConfig(max_failures=2, hold_steps=4))
    assert res.failed_calls == 2 and res.calls == 0
    assert "is the gateway running" in res.error
    assert env.steps == 4  # held for hold_steps between the two failed calls, then gave up
    np.testing.assert_allclose(env.state()[:6], HOME[:6], atol=0.02)


def test_cli_simulate_remote_json_and_video(standin, tmp_path):
    url = standin("ok")
    video = tmp_path / "ep.mp4"
    out = CliRunner().invoke(app, ["simulate", "--task", "push-left", "--policy", "remote", "--server", url,
                                   "--json", "--video", str(video), "--future", "--execute-n", "26"],
                             catch_exceptions=False)
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout.strip().splitlines()[-1])
    assert {"task", "episodes", "success_rate", "follow_score", "per_episode"} <= set(doc)
    assert doc["task"] == "push-left" and doc["episodes"] == 1 and doc["success_rate"] == 0.0
    with av.open(str(video)) as c:
        frame = next(c.decode(video=0))
        assert (frame.height, frame.width) == (512, 1152)  # 3 views, predicted frames beneath
        n = sum(1 for _ in c.decode(video=0)) + 1
    assert n == get_task("push-left").max_steps


def test_run_config_validation():
    import pytest
    with pytest.raises(ValueError, match="policy"):
        RunConfig("push-left", policy="magic")
