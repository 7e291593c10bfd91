"""compose.yaml runs as written: every service's command, with compose's ${VAR:-default}
interpolation applied, parses with the real CLI it names (services.cli, robot_client), and the
checkpoint the workers read by default is the shipped one. (The sim profile once ran
`robot_client --url ...`, an option that never existed, and the workers mounted ./checkpoints, the
parent folder, where the comment said a checkpoint goes.)"""

from __future__ import annotations

import dataclasses
import re
import shlex
from pathlib import Path

import pytest
import typer

yaml = pytest.importorskip("yaml", reason="pyyaml is a declared test dependency (pyproject [test])")

ROOT = Path(__file__).resolve().parents[1]
VAR = re.compile(r"\$\{(\w+)(?::-((?:[^${}]|\$\{[^}]*\})*))?\}")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's ${VAR} / ${VAR:-default} (defaults may nest one level), env first."""
    while (m := VAR.search(text)) is not None:
        name, default = m.group(1), m.group(2) or ""
        text = text[:m.start()] + env.get(name, interpolate(default, env)) + text[m.end():]
    return text


def compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def command_of(service: dict, env: dict[str, str]) -> list[str]:
    cmd = service["command"]
    return shlex.split(interpolate(cmd, env)) if isinstance(cmd, str) else [interpolate(c, env) for c in cmd]


def parse_with_cli(argv: list[str]) -> dict:
    """Parse `python -m services.cli ...` or `python -m robot_client ...` with the real CLI (types,
    choices, required options checked), without running it; the parsed options by field name.
    geact's serve/worker/gateway are tyro CLIs of their settings classes (geact_server/tyro_cli.py);
    robot_client's commands are click ones."""
    assert argv[:2] == ["python", "-m"], argv
    module, args = argv[2], argv[3:]
    if module == "services.cli":
        from geact_server.tyro_cli import parse
        from services.cli import GatewaySettings, ServeSettings, WorkerSettings

        classes = {"serve": ServeSettings, "worker": WorkerSettings, "gateway": GatewaySettings}
        assert args[0] in classes, f"services.cli has no command {args[0]!r} (has {sorted(classes)})"
        return dataclasses.asdict(parse(classes[args[0]], args[1:]))
    if module != "robot_client":
        raise AssertionError(f"compose runs an unknown module {module!r}")
    from robot_client.cli import app

    group = typer.main.get_command(app)
    sub, rest = args[0], args[1:]
    assert sub in group.commands, f"{module} has no command {sub!r} (has {sorted(group.commands)})"
    return group.commands[sub].make_context(sub, list(rest)).params


ENVS = [{}, {"GEACT_SOURCE": "--preset small", "GEACT_DEVICE": "cpu", "GEACT_TASK": "pick-blue-cube-right"}]


@pytest.mark.parametrize("env", ENVS, ids=["defaults", "overrides"])
def test_every_command_parses_with_its_cli(env):
    services = compose()["services"]
    checked = []
    for name, svc in services.items():
        if "command" not in svc or svc.get("image", "").startswith("eclipse/zenoh"):
            continue
        params = parse_with_cli(command_of(svc, env))
        checked.append(name)
        if name in ("grounding", "svp", "idm"):
            src = params.get("checkpoint"), params.get("preset")
            assert src == (("/ckpt", None) if not env else (None, "small")), (name, src)
    assert sorted(checked) == ["gateway", "grounding", "idm", "sim", "svp"]


def test_the_sim_profile_drives_the_model_through_the_gateway():
    params = parse_with_cli(command_of(compose()["services"]["sim"], {}))
    assert params["policy"] == "remote" and params["server"] == "http://gateway:8000"
    from robot_client.tasks import task_names

    assert params["task"] in task_names()


def test_the_default_mount_is_the_shipped_checkpoint():
    (mount,) = compose()["x-geact"]["volumes"]
    host, target, _ = interpolate(mount, {}).split(":")
    assert target == "/ckpt" and (ROOT / host / "manifest.json").is_file(), f"{host} is not a checkpoint folder"


def test_interpolation():
    assert interpolate("${A:-x ${B:-y}}", {}) == "x y"
    assert interpolate("${A:-x ${B:-y}}", {"B": "b"}) == "x b"
    assert interpolate("${A:-x}", {"A": "a"}) == "a"


def test_the_secured_variant_puts_every_process_on_the_profile(tmp_path):
    """compose.secure.yaml: each gateway/worker command parses with --secure (the profile checked as
    at start: here a real `geact certs` folder stands in for the /certs mount) and dials tls/;
    zenohd's config names the files under /certs, where the variant mounts the profile."""
    import json

    from services.certs import CertsSettings, make_profile

    make_profile(CertsSettings(out=str(tmp_path), hosts=("router",)))
    secure = yaml.safe_load((ROOT / "compose.secure.yaml").read_text())["services"]
    base = compose()["services"]
    assert set(secure) <= set(base)
    for name in ("gateway", "grounding", "svp", "idm"):
        argv = [a.replace("/certs", str(tmp_path)) for a in command_of(secure[name], {})]
        params = parse_with_cli(argv)
        assert params["secure"] == str(tmp_path), name
        assert all(ep.startswith("tls/") for ep in params["zenoh"]["connect"]), name
        (mount,) = secure[name]["volumes"]
        assert interpolate(mount, {}).split(":")[1] == "/certs"
    router = json.loads((tmp_path / "zenohd.json5").read_text())
    tls = router["transport"]["link"]["tls"]
    assert tls["listen_certificate"] == "/certs/router/cert.pem" and tls["enable_mtls"] is True
    assert secure["router"]["command"][:2] == ["-c", "/certs/zenohd.json5"]
