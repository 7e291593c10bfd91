"""The robot_client CLI: tasks listing, scripted and expert simulate --json, stress --json, helpful errors."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from robot_client.cli import app
from robot_client.tasks import task_names

runner = CliRunner()


def test_tasks_lists_every_task():
    out = runner.invoke(app, ["tasks", "--json"])
    assert out.exit_code == 0
    assert [t["name"] for t in json.loads(out.stdout)] == list(task_names())
    out = runner.invoke(app, ["tasks", "--tag", "grounding"])
    assert out.stdout.count("ground-") == 6


def test_simulate_scripted_json():
    out = runner.invoke(app, ["simulate", "--task", "pick-green-cube-right", "--policy", "scripted", "--headless",
                              "--json", "--seed", "3"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert doc["policy"].startswith("scripted (in-process expert")
    assert doc["success_rate"] == 1.0 and doc["follow_score"] == 1.0
    assert doc["per_episode"][0]["seed"] == 3


def test_simulate_expert_json():
    out = runner.invoke(app, ["simulate", "--task", "pick-blue-cube-right", "--policy", "expert", "--headless",
                              "--json", "--seed", "5"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert doc["success_rate"] == 1.0 and doc["follow_score"] == 1.0
    assert doc["per_episode"][0]["calls"] >= 3  # re-planned every chunk


def test_simulate_policy_errors():
    out = runner.invoke(app, ["simulate", "--task", "pick-red-cube-left", "--policy", "expret"])
    assert out.exit_code != 0 and "scripted|expert|remote" in out.output and "expret" in out.output
    out = runner.invoke(app, ["simulate", "--task", "pick-red-cube-left", "--policy", "expert", "--openpi",
                              "127.0.0.1:9"])
    assert out.exit_code != 0 and "--openpi" in out.output


def test_an_address_means_the_remote_model_never_a_silent_expert():
    """`--server URL` without --policy used to run the scripted expert and print SR 100% against a
    dead port. Now the remote policy runs, fails to reach the dead port and says so (exit 2)."""
    from services.launcher import free_port

    url = f"http://127.0.0.1:{free_port()}"
    out = runner.invoke(app, ["simulate", "--task", "pick-red-cube-left", "--server", url, "--timeout", "2"])
    assert out.exit_code == 2, out.output
    assert f"[remote {url}]" in out.output and "SR 0%" in out.output and "FAIL" in out.output, out.output


def test_an_expert_beside_an_address_is_refused():
    for flags in (["--server", "http://127.0.0.1:8000"], ["--zenoh", "tcp/127.0.0.1:7447"]):
        for cmd in (["simulate", "--task", "pick-red-cube-left", "--policy", "expert"],
                    ["stress", "--scenario", "arm-switch", "--policy", "scripted"]):
            out = runner.invoke(app, [*cmd, *flags])
            assert out.exit_code != 0 and flags[0] in out.output and "in-process" in out.output, out.output


def test_choose_policy():
    from robot_client.control.policy_choice import choose_policy, policy_label

    assert choose_policy(None) == choose_policy(None, zenoh="tcp/x:1") == choose_policy(None, openpi="h:1") == "remote"
    assert choose_policy("expert") == "expert" and choose_policy("remote", server="http://h") == "remote"
    assert policy_label("remote", None, "tcp/x:1", None) == "remote zenoh tcp/x:1"
    assert policy_label("remote", None, None, None) == "remote http://127.0.0.1:8000"


def test_unknown_task_suggests():
    out = runner.invoke(app, ["simulate", "--task", "pick-red-cube-lft"])
    assert out.exit_code != 0 and "pick-red-cube-left" in out.output


def test_stress_json():
    out = runner.invoke(app, ["stress", "--scenario", "arm-switch", "--policy", "scripted", "--trials", "1", "--json"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert doc["task"] == "arm-switch" and doc["success_rate"] == 1.0
    assert len(doc["per_episode"][0]["extra"]["switches"]) == 1
