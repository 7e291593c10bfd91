"""`geact serve`'s options are ServeSettings' fields (geact_server/dataclass_cli.py): every field has
its flag, and the flags parse into the ServeSettings the hand-written options built (no stack starts)."""

import dataclasses
import os

import pytest
import typer
from typer.testing import CliRunner

import services.launcher as launcher
from services.cli import register
from services.launcher import ServeSettings, parse_replicas


def _app() -> typer.Typer:
    app = typer.Typer()
    register(app)
    return app


def test_every_serve_settings_field_is_a_flag():
    cmd = typer.main.get_command(_app()).commands["serve"]
    params = {p.name: p for p in cmd.params}
    for f in dataclasses.fields(ServeSettings):
        assert f.name in params and f.metadata.get("help"), f"ServeSettings.{f.name} has no `geact serve` flag"
    opts = {o for p in cmd.params for o in p.opts}
    for flag in ("--preset --checkpoint --http-host --http-port --zenoh-listen --replicas --torch-threads --runtime "
                 "--max-batch --max-wait-ms --stage-timeout --ready-timeout --state-file --openpi-port "
                 "--worker-metrics-port --grace").split():  # today's spellings, and --grace (grace_s) new
        assert flag in opts, flag


@pytest.fixture
def served(monkeypatch):
    got = []

    def fake_run_stack(s):
        got.append(s)
        return 0

    def fake_exit(rc):
        raise SystemExit(rc)

    monkeypatch.setattr(launcher, "run_stack", fake_run_stack)
    monkeypatch.setattr(os, "_exit", fake_exit)

    def run(*argv):
        r = CliRunner().invoke(_app(), ["serve", *argv], env={"COLUMNS": "250"})
        return r, (got.pop() if got else None)

    return run


def test_serve_flags_parse_to_the_same_settings(served, tmp_path):
    r, s = served("--preset", "debug", "--http-host", "0.0.0.0", "--http-port", "8123", "--zenoh-listen",
                  "tcp/127.0.0.1:7555", "--replicas", "svp=2,idm=3", "--torch-threads", "2", "--runtime", "eager",
                  "--max-batch", "4", "--max-wait-ms", "2.5", "--stage-timeout", "7", "--ready-timeout", "60",
                  "--state-file", str(tmp_path / "state.json"), "--openpi-port", "8001", "--worker-metrics-port",
                  "9300", "--grace", "2")
    assert r.exit_code == 0, r.output
    assert s == ServeSettings(preset="debug", checkpoint=None, http_host="0.0.0.0", http_port=8123,
                              zenoh_listen="tcp/127.0.0.1:7555", replicas=parse_replicas("svp=2,idm=3"),
                              torch_threads=2, runtime="eager", max_batch=4, max_wait_ms=2.5, stage_timeout_s=7.0,
                              ready_timeout_s=60.0, grace_s=2.0, state_file=str(tmp_path / "state.json"),
                              openpi_port=8001, worker_metrics_port=9300)
    r, s = served("--preset", "debug")
    assert r.exit_code == 0 and s == ServeSettings(preset="debug")  # the defaults are the fields'


@pytest.mark.parametrize("argv, says", [
    (["--preset", "debug", "--replicas", "dit=2"], ["--replicas", "got 'dit=2'"]),
    (["--preset", "debug", "--runtime", "eagr"], ["--runtime", "eager"]),
    (["--preset", "debug", "--checkpoint", "/x"], ["not both"]),
    (["--preset", "debug", "--torch-threads", "0"], ["--torch-threads"]),
])
def test_serve_bad_values_name_the_flag(served, argv, says):
    r, s = served(*argv)
    assert r.exit_code == 2 and s is None
    for x in says:
        assert x in r.output, r.output
