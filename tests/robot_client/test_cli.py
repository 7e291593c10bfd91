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
    out = runner.invoke(app, ["simulate", "--task", "pick-green-cube-right", "--headless", "--json", "--seed", "3"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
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


def test_unknown_task_suggests():
    out = runner.invoke(app, ["simulate", "--task", "pick-red-cube-lft"])
    assert out.exit_code != 0 and "pick-red-cube-left" in out.output


def test_stress_json():
    out = runner.invoke(app, ["stress", "--scenario", "arm-switch", "--trials", "1", "--json"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert doc["task"] == "arm-switch" and doc["success_rate"] == 1.0
    assert len(doc["per_episode"][0]["extra"]["switches"]) == 1
