"""`geact serve | worker | gateway`'s command lines are the fields of ServeSettings, WorkerSettings and
GatewaySettings (tyro, geact_server/tyro_cli.py, nested ZenohSettings/BatchSettings flattened): every
field has its flag or a reason, the flags parse into the settings the hand-written options built,
settings -> to_argv -> parsed gives them back, and the launcher's children's command lines are
their settings written so (no stack starts)."""

import dataclasses
import os

import pytest
import typer
from typer.testing import CliRunner

from geact_proto.zconfig import DEFAULT_ENDPOINT, ZenohSettings

import services.gateway.app as gateway_app
import services.gateway.server as gateway_server
import services.launcher as launcher
import services.worker as worker_mod
from geact_server.tyro_cli import flags, parse, to_argv
from services.batching import BatchSettings
from services.cli import register
from services.gateway.settings import GatewaySettings, StageTimeouts
from services.launcher import ServeSettings, Stack, parse_replicas
from services.worker import WorkerSettings


def _app() -> typer.Typer:
    app = typer.Typer()
    register(app)
    return app


def test_todays_serve_flags_stay():
    """Every field has a flag (test_every_field_nested_included_has_a_flag_or_a_reason); these are
    the spellings users and docs know, nested BatchSettings' --max-batch/--max-wait-ms included."""
    opts = {s for f in flags(ServeSettings) for s in f.spellings}
    for flag in ("--preset --checkpoint --http-host --http-port --zenoh-listen --replicas --torch-threads --runtime "
                 "--max-batch --max-wait-ms --stage-timeout --ready-timeout --state-file --openpi-port "
                 "--worker-metrics-port --grace --keep-going --drain-timeout --dtype").split():  # today's, and the new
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
                  "9300", "--grace", "2", "--drain-timeout", "1", "--dtype", "bf16")
    assert r.exit_code == 0, r.output
    assert s == ServeSettings(preset="debug", checkpoint=None, http_host="0.0.0.0", http_port=8123,
                              zenoh_listen="tcp/127.0.0.1:7555", replicas=parse_replicas("svp=2,idm=3"),
                              torch_threads=2, runtime="eager", dtype="bf16", batch=BatchSettings(4, 2.5),
                              stage_timeout_s=7.0, ready_timeout_s=60.0, grace_s=2.0, drain_timeout_s=1.0,
                              state_file=str(tmp_path / "state.json"), openpi_port=8001, worker_metrics_port=9300)
    r, s = served("--preset", "debug")
    assert r.exit_code == 0 and s == ServeSettings(preset="debug")  # the defaults are the fields'


@pytest.mark.parametrize("argv, says", [
    (["--preset", "debug", "--replicas", "dit=2"], ["--replicas", "got 'dit=2'"]),
    (["--preset", "debug", "--runtime", "eagr"], ["--runtime", "eager"]),
    (["--preset", "debug", "--checkpoint", "/x"], ["not both"]),
    (["--preset", "debug", "--torch-threads", "0"], ["--torch-threads"]),
    (["--preset", "debug", "--dtype", "float64"], ["--dtype", "'fp32', 'bf16', 'fp16'"]),
    (["--preset", "debug", "--drain-timeout", "-1"], ["--drain-timeout"]),
])
def test_serve_bad_values_name_the_flag(served, argv, says):
    r, s = served(*argv)
    assert r.exit_code == 2 and s is None
    for x in says:
        assert x in r.output, r.output


# ------------------------------------------------------------------ worker, gateway; round trips

@pytest.mark.parametrize("cls", [ServeSettings, WorkerSettings, GatewaySettings], ids=lambda c: c.__name__)
def test_every_field_nested_included_has_a_flag_or_a_reason(cls):
    """Every init field is on the command line (a nested one through its fields), with help, or says
    why it has no flag (tyro.conf.Suppress, its docstring "No flag: ...")."""
    got = flags(cls)
    assert {f.path[0] for f in got} == {f.name for f in dataclasses.fields(cls) if f.init}
    for f in got:
        if f.suppressed:
            assert f.doc.startswith("No flag: "), f"{cls.__name__}.{f.label} has neither a flag nor a reason"
        else:
            assert f.doc, f"{cls.__name__}.{f.label} has no help"


def _text(f) -> str:
    """A flag's default as its command line writes it (what --help shows)."""
    return " ".join(f.lowered.str_from_instance(f.default))


def test_todays_worker_and_gateway_flags_stay():
    """The spellings compose.yaml, docs/serving.md, the tests and the launcher use, and each default."""
    def defaults(cls):
        return {f.flag: (None if f.positional else _text(f)) for f in flags(cls) if not f.suppressed}

    assert defaults(WorkerSettings) == {
        "kind": None, "--connect": DEFAULT_ENDPOINT, "--listen": "", "--mode": "peer", "--preset": "None",
        "--checkpoint": "None", "--seed": "0", "--worker-id": "None", "--max-batch": "8", "--max-wait-ms": "1.0",
        "--torch-threads": "1", "--runtime": "default", "--dtype": "fp32", "--device": "cpu", "--metrics-port": "None",
        "--metrics-host": "127.0.0.1", "--log-level": "info", "--secure": "None"}
    assert defaults(GatewaySettings) == {
        "--zenoh-listen": DEFAULT_ENDPOINT, "--connect": "", "--mode": "peer", "--http-host": "127.0.0.1",
        "--http-port": "8000", "--stage-timeout": "10.0", "--max-body-mb": "32.0", "--body-timeout": "30.0",
        "--model-name": "None", "--instance-id": "None", "--log-level": "info", "--openpi-port": "None",
        "--console-robots": "8", "--drain-timeout": "2.0", "--secure": "None"}


@pytest.fixture
def worker_cli(monkeypatch):
    """Run `geact worker ...` up to the WorkerSettings it serves."""
    got = []
    monkeypatch.setattr(worker_mod, "run_worker", lambda s: got.append(s) or 0)
    monkeypatch.setattr(os, "_exit", lambda rc: (_ for _ in ()).throw(SystemExit(rc)))

    def run(*argv, env=None):
        r = CliRunner().invoke(_app(), ["worker", *argv], env={"COLUMNS": "250", **(env or {})})
        return r, (got.pop() if got else None)

    return run


@pytest.fixture
def gateway_cli(monkeypatch):
    """Run `geact gateway ...` up to the GatewaySettings it serves, and how it serves them."""
    got = []
    monkeypatch.setattr(gateway_app, "create_app", lambda settings, openpi=None: (settings, openpi))
    monkeypatch.setattr(gateway_server, "serve_http", lambda app, **kw: got.append((*app, kw)))

    def run(*argv, env=None):
        r = CliRunner().invoke(_app(), ["gateway", *argv], env={"COLUMNS": "250", "GEACT_API_TOKEN": "",
                                                                 **(env or {})})
        return r, (got.pop() if got else (None, None, None))

    return run


def test_worker_flags_parse_to_the_same_settings(worker_cli):
    """The command lines compose.yaml, the docs and the old launcher wrote, as the hand-written options
    turned them into WorkerSettings."""
    r, s = worker_cli("svp", "--connect", "tcp/router:7447", "--device", "cuda:0", "--preset", "small",
                      "--max-batch", "4", "--max-wait-ms", "2.5", "--torch-threads", "2", "--runtime", "eager",
                      "--metrics-port", "9300", "--listen", "tcp/127.0.0.1:7001, tcp/127.0.0.1:7002",
                      "--mode", "client", "--seed", "3", "--worker-id", "w1", "--metrics-host", "0.0.0.0")
    assert r.exit_code == 0, r.output
    assert s == WorkerSettings(kind="svp", zenoh=ZenohSettings.from_strings(
        listen="tcp/127.0.0.1:7001,tcp/127.0.0.1:7002", connect="tcp/router:7447", mode="client"), preset="small",
        seed=3, worker_id="w1", batch=BatchSettings(4, 2.5), torch_threads=2, device="cuda:0", runtime="eager",
        metrics_port=9300, metrics_host="0.0.0.0")
    r, s = worker_cli("idm", "--preset", "debug")
    assert r.exit_code == 0 and s == WorkerSettings(kind="idm", zenoh=ZenohSettings(connect=(DEFAULT_ENDPOINT,)),
                                                    preset="debug")


def test_worker_threads_default_from_the_environment(worker_cli):
    r, s = worker_cli("idm", "--preset", "debug", env={"GEACT_TORCH_THREADS": "3"})  # compose.yaml sets it
    assert r.exit_code == 0 and s.torch_threads == 3, r.output
    r, s = worker_cli("idm", "--preset", "debug", "--torch-threads", "2", env={"GEACT_TORCH_THREADS": "3"})
    assert r.exit_code == 0 and s.torch_threads == 2
    r, s = worker_cli("idm", "--preset", "debug", env={"GEACT_TORCH_THREADS": "0"})
    assert r.exit_code == 2 and s is None and "GEACT_TORCH_THREADS" in r.output


@pytest.mark.parametrize("argv, says", [
    (["gpu", "--preset", "debug"], ["'gpu'", "'grounding', 'svp', 'idm'"]),
    (["idm", "--preset", "debug", "--max-batch", "0"], ["--max-batch"]),
    (["idm", "--preset", "debug", "--max-wait-ms", "-1"], ["--max-wait-ms"]),
    (["idm", "--preset", "debug", "--torch-threads", "0"], ["--torch-threads"]),
    (["idm", "--preset", "debug", "--metrics-port", "70000"], ["--metrics-port"]),
    (["idm", "--preset", "debug", "--runtime", "eagr"], ["--runtime", "eager"]),
    (["idm", "--preset", "debug", "--checkpoint", "/x"], ["not both"]),
    (["idm", "--preset", "nope"], ["--preset"]),
    (["idm", "--preset", "debug", "--mode", "client", "--connect", ""], ["--mode", "client", "connect"]),
])
def test_worker_bad_values_name_the_flag(worker_cli, argv, says):
    r, s = worker_cli(*argv)
    assert r.exit_code == 2 and s is None, r.output
    for x in says:
        assert x in r.output, r.output


def test_gateway_flags_parse_to_the_same_settings(gateway_cli):
    """The command lines compose.yaml, the docs and the old launcher wrote, as the hand-written options
    turned them into GatewaySettings and served them."""
    r, (s, openpi, kw) = gateway_cli("--mode", "peer", "--zenoh-listen", "", "--connect", "tcp/router:7447",
                                     "--http-host", "0.0.0.0", "--http-port", "8001", "--stage-timeout", "7",
                                     "--model-name", "geact-small", "--openpi-port", "8002", "--max-body-mb", "1.5",
                                     "--body-timeout", "12", "--console-robots", "0", "--drain-timeout", "0.5",
                                     "--log-level", "warning", env={"GEACT_API_TOKEN": "s3cret"})
    assert r.exit_code == 0, r.output
    assert s == GatewaySettings(zenoh=ZenohSettings(connect=("tcp/router:7447",)), timeouts=StageTimeouts.uniform(7),
                                api_token="s3cret", max_body_bytes=int(1.5 * 1024 * 1024), body_timeout_s=12.0,
                                model_name="geact-small", console_robots=0, http_host="0.0.0.0", http_port=8001,
                                openpi_port=8002, drain_timeout_s=0.5, log_level="warning")
    assert (openpi.port, openpi.host) == (8002, "0.0.0.0")
    assert kw == dict(drain_s=0.5, host="0.0.0.0", port=8001, log_level="warning", access_log=False,
                      timeout_graceful_shutdown=2)
    r, (s, openpi, kw) = gateway_cli()
    assert r.exit_code == 0 and s == GatewaySettings() and openpi is None  # the defaults are the fields'
    assert (kw["host"], kw["port"], kw["drain_s"]) == ("127.0.0.1", 8000, 2.0)


@pytest.mark.parametrize("argv, says", [
    (["--stage-timeout", "0"], ["--stage-timeout"]),
    (["--stage-timeout", "700"], ["--stage-timeout", "(0, 600]"]),
    (["--body-timeout", "5000"], ["--body-timeout"]),
    (["--console-robots", "-1"], ["--console-robots"]),
    (["--openpi-port", "70000"], ["--openpi-port"]),
    (["--max-body-mb", "0"], ["max_body_bytes", ">= 1024"]),
    (["--mode", "server"], ["--mode", "server"]),
    (["--zenoh-listen", "localhost"], ["--zenoh-listen", "tcp/127.0.0.1:7447"]),
])
def test_gateway_bad_values_name_the_flag(gateway_cli, argv, says):
    r, (s, _, _) = gateway_cli(*argv)
    assert r.exit_code == 2 and s is None, r.output
    for x in says:
        assert x in r.output, r.output


def _profile() -> str:
    """A real security profile for --secure (its files are checked when the settings are built)."""
    import tempfile

    from services.certs import CertsSettings, make_profile

    return make_profile(CertsSettings(out=tempfile.mkdtemp(prefix="geact-cli-profile-")))["dir"]


PROFILE = _profile()
# Non-default values in every field that has a flag (preset and checkpoint exclude each other: two of each).
SERVE = [ServeSettings(preset="debug", http_host="0.0.0.0", http_port=8123, zenoh_listen="tcp/127.0.0.1:7555",
                       replicas=parse_replicas("svp=2,idm=3"), torch_threads=2, runtime="eager", dtype="fp16",
                       batch=BatchSettings(4, 2.5), stage_timeout_s=7.0, ready_timeout_s=60.0, grace_s=2.0,
                       drain_timeout_s=0.5, state_file="/s.json", openpi_port=8001, worker_metrics_port=9300,
                       keep_going=True),
         ServeSettings(checkpoint="/ckpt", secure=PROFILE)]
WORKER = [WorkerSettings(kind="svp", zenoh=ZenohSettings(mode="client", listen=("tcp/127.0.0.1:7001",),
                                                         connect=("tcp/a:7447", "tcp/b:7447")),
                         preset="small", seed=3, worker_id="w1", batch=BatchSettings(4, 2.5), torch_threads=2,
                         device="cuda:0", runtime="compiled", dtype="bf16", metrics_port=0, metrics_host="0.0.0.0",
                         log_level="debug"),
          WorkerSettings(kind="idm", checkpoint="/ckpt", zenoh=ZenohSettings(), secure=PROFILE)]
GATEWAY = [GatewaySettings(zenoh=ZenohSettings(mode="client", listen=(), connect=("tcp/router:7447",)),
                           timeouts=StageTimeouts.uniform(40.0), max_body_bytes=5_000_000, body_timeout_s=12.5,
                           model_name="geact-x", instance_id="abc123", console_robots=2, http_host="0.0.0.0",
                           http_port=8001, openpi_port=0, drain_timeout_s=0.5, log_level="warning", secure=PROFILE)]


@pytest.mark.parametrize("settings", [*SERVE, *WORKER, *GATEWAY], ids=lambda s: type(s).__name__)
def test_settings_to_argv_parse_back(settings):
    assert parse(type(settings), to_argv(settings)) == settings


@pytest.mark.parametrize("group", [SERVE, WORKER, GATEWAY], ids=["serve", "worker", "gateway"])
def test_the_round_trips_set_every_flag(group):
    written = {a for s in group for a in to_argv(s)}
    for f in flags(type(group[0])):
        assert f.positional or f.suppressed or set(f.spellings) & written, f.flag


def test_the_commands_parse_to_argv_back(served, worker_cli, gateway_cli):
    """Through the real commands (their preset/checkpoint and runtime checks, the token from the env)."""
    for s in SERVE:
        r, got = served(*to_argv(s))
        assert r.exit_code == 0 and got == s, r.output
    for s in WORKER:
        r, got = worker_cli(*to_argv(s))
        assert r.exit_code == 0 and got == s, r.output
    r, (got, _, _) = gateway_cli(*to_argv(GATEWAY[0]))
    assert r.exit_code == 0 and got == GATEWAY[0], r.output


def test_to_argv_refuses_what_no_flag_says():
    with pytest.raises(ValueError, match="GatewaySettings.api_token has no flag"):
        to_argv(GatewaySettings(api_token="s3cret"))
    with pytest.raises(ValueError, match="--stage-timeout gives every stage one timeout"):
        to_argv(GatewaySettings(timeouts=StageTimeouts(grounding=3.0)))
    with pytest.raises(ValueError, match="WorkerSettings.zenoh.shm_pool_bytes has no flag"):
        to_argv(WorkerSettings(kind="idm", preset="debug", zenoh=ZenohSettings(shm_pool_bytes=1 << 21)))


def _spawned(s: ServeSettings) -> tuple[Stack, dict[str, list[str]]]:
    stack, calls = Stack(s), {}
    stack._spawn = lambda name, args: calls.__setitem__(name, args)
    stack.start()
    return stack, calls


def test_the_launcher_writes_each_childs_settings_as_its_flags():
    """What the children parse is what the hand-written flag lists gave them."""
    s = SERVE[0]
    stack, calls = _spawned(s)
    assert list(calls) == ["gateway", "grounding-0", "svp-0", "svp-1", "idm-0", "idm-1", "idm-2"]
    assert calls["gateway"][0] == "gateway" and parse(GatewaySettings, calls["gateway"][1:]) == GatewaySettings(
        zenoh=ZenohSettings(listen=("tcp/127.0.0.1:7555",)), timeouts=StageTimeouts.uniform(7.0),
        model_name="geact-debug", instance_id=stack.instance, http_host="0.0.0.0", http_port=8123, openpi_port=8001,
        drain_timeout_s=0.5)
    for port, name in enumerate(list(calls)[1:], start=9300):
        assert calls[name][:2] == ["worker", name.rsplit("-", 1)[0]]
        assert parse(WorkerSettings, calls[name][1:]) == WorkerSettings(
            kind=name.rsplit("-", 1)[0], zenoh=ZenohSettings(connect=("tcp/127.0.0.1:7555",)), preset="debug",
            batch=BatchSettings(4, 2.5), torch_threads=2, runtime="eager", dtype="fp16", metrics_port=port)
    stack, calls = _spawned(ServeSettings(checkpoint="/ckpt"))
    assert parse(GatewaySettings, calls["gateway"][1:]) == GatewaySettings(model_name="geact",
                                                                                instance_id=stack.instance)
    assert parse(WorkerSettings, calls["idm-0"][1:]) == WorkerSettings(kind="idm", checkpoint="/ckpt")
    assert "--torch-threads" in calls["idm-0"]  # always: GEACT_TORCH_THREADS in the launcher's env must not win


def test_serve_reports_a_childs_bad_settings_before_starting_any(capsys):
    assert launcher.run_stack(ServeSettings(preset="debug", worker_metrics_port=65535)) == 2
    assert "WorkerSettings.metrics_port: expected 0..65535" in capsys.readouterr().out


@pytest.mark.parametrize("dtype, expected", [("fp32", "float32"), ("bf16", "bfloat16"), ("fp16", "float16")])
def test_worker_dtype_is_what_its_stages_compute_in(dtype, expected):
    """--dtype reaches the model: the IDM's layers run in it (Policy.autocast_dtype), the actions
    it returns stay float32, and fp32 means no autocast at all."""
    import torch

    policy = worker_mod.load_policy(WorkerSettings(kind="idm", preset="debug", dtype=dtype))
    assert policy.autocast_dtype == (None if dtype == "fp32" else getattr(torch, expected))
    seen = []
    linear = next(m for m in policy.idm.modules() if isinstance(m, torch.nn.Linear))
    hook = linear.register_forward_hook(lambda mod, args, out: seen.append(out.dtype))
    c = policy.cfg
    lat = torch.zeros(1, c.svp.views, 1, c.idm.tokens_per_frame, c.idm.latent_channels)
    dense, _ = policy.inverse_dynamics(lat, lat.expand(-1, -1, c.svp.frames - c.svp.cond_frames, -1, -1),
                                       torch.zeros(1, c.idm.action_dim), [c.embodiments[0]])
    hook.remove()
    assert seen and set(seen) == {getattr(torch, expected)} and dense.dtype == torch.float32
