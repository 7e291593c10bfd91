"""The secured bus (geact_proto/zsecurity.py, `geact certs`, `--secure DIR`) on loopback with the real
Zenoh: who may connect, what each role may read, write, serve and call, the secured stack serving
POST /act and the Zenoh observation path, and misconfigured profiles failing at start by name."""

from __future__ import annotations

import datetime
import json
import shutil
import subprocess
import sys
import time

import pytest

from geact_proto.client import ServerUnreachable, ZenohPolicyClient
from geact_proto.zconfig import ZenohSettings, build_config, config_dict, explicit_endpoints, secured, zenoh_config
from geact_proto.zsecurity import SecurityError, SecurityProfile, check_certificate, role_rules, secure_endpoint

from benchmarks.secure_bus.attacks import Bus, markdown, observation, run_attacks
from services.certs import _CA, CertsSettings, _write_cert, _write_key, make_profile
from services.gateway import GatewaySettings
from services.launcher import free_port
from services.worker_settings import WorkerSettings
from tests.fixtures.bodies import json_body
from tests.fixtures.network import endpoint
from tests.fixtures.stack import inprocess_stack

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")


@pytest.fixture(scope="module")
def profile(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("profile")
    make_profile(CertsSettings(out=str(out), robots=("sim", "r2")))
    return str(out)


@pytest.fixture(scope="module")
def secured_stack(profile, debug_policy):
    with inprocess_stack(debug_policy, suffix="sec", secure=profile) as s:
        yield s


def _expire(profile_dir: str, role: str, out) -> str:
    """A copy of the profile whose `role` certificate (same CA) expired yesterday."""
    shutil.copytree(profile_dir, out)
    ca, _ = _CA.open_or_create(out, 1, 0)
    key, cert = ca.issue(role, (), 1, not_after=datetime.datetime.now(datetime.timezone.utc)
                         - datetime.timedelta(days=1))
    _write_key(out / role / "key.pem", key)
    _write_cert(out / role / "cert.pem", cert)
    return str(out)


# -- the profile and its rules (no network) ----------------------------------------------------------


def test_profile_has_every_role_and_rerun_keeps_it(profile, tmp_path):
    p = SecurityProfile.load(profile)
    assert p.auth == "mtls" and set(p.robots) == {"sim", "r2"}
    assert {"gateway", "worker-grounding", "worker-svp", "worker-idm", "robot-sim", "robot-r2"} <= set(p.roles)
    copy = tmp_path / "p"
    shutil.copytree(profile, copy)
    again = make_profile(CertsSettings(out=str(copy), robots=("r3",)))
    assert again["issued"] == ["robot-r3"] and not again["new_ca"]  # the CA and valid certificates are kept
    assert SecurityProfile.load(copy).robots == ("sim", "r2", "r3")
    router = json.loads((copy / "zenohd.json5").read_text())
    assert router["access_control"]["default_permission"] == "deny"
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True


def test_rules_give_each_role_only_its_keys():
    robot = {r["id"]: r for r in role_rules("robot-r1")}
    assert robot["robot-r1:in-put"]["key_exprs"] == ["geact/v1/robots/r1/observations"]
    assert all("r2" not in k for r in robot.values() for k in r["key_exprs"])
    idm = [k for r in role_rules("worker-idm") for k in r["key_exprs"]]
    assert "geact/v1/stages/idm/*" in idm and not any("/plan/" in k or "/robots/" in k for k in idm)
    with pytest.raises(SecurityError, match="role"):
        role_rules("admin")


def test_endpoints_become_tls_and_nothing_else_is_accepted():
    assert secure_endpoint("tcp/127.0.0.1:7447") == "tls/127.0.0.1:7447"
    assert secure_endpoint("tls/h:1") == "tls/h:1"
    with pytest.raises(SecurityError, match="udp/"):
        secure_endpoint("udp/127.0.0.1:7447")


def test_secured_settings_carry_tls_credentials_and_the_acl_only_when_listening(profile):
    hub = config_dict(secured(ZenohSettings(listen=("tcp/127.0.0.1:1",)), profile, "gateway"))
    assert hub["listen/endpoints"] == ["tls/127.0.0.1:1"] and hub["access_control"]["enabled"] is True
    assert hub["transport/link/tls"]["enable_mtls"] is True
    peer = config_dict(secured(ZenohSettings(connect=("tcp/127.0.0.1:1",)), profile, "worker-svp"))
    assert "access_control" not in peer and peer["transport/link/tls"]["connect_certificate"].endswith(
        "worker-svp/cert.pem")
    build_config(secured(ZenohSettings(connect=("tcp/127.0.0.1:1",)), profile, "robot-sim"))  # zenoh takes it


# -- misconfigured profiles fail at start, naming the file ---------------------------------------------


def test_missing_key_fails_at_start_naming_the_file(profile, tmp_path):
    bad = tmp_path / "p"
    shutil.copytree(profile, bad)
    (bad / "worker-idm" / "key.pem").unlink()
    with pytest.raises(SecurityError, match=r"worker-idm/key\.pem: missing"):
        WorkerSettings(kind="idm", secure=str(bad), preset="debug")
    with pytest.raises(SecurityError, match=r"profile\.json: no security profile"):
        GatewaySettings(secure=str(tmp_path / "nowhere"))


def test_expired_certificate_fails_at_start_naming_the_file(profile, tmp_path):
    bad = _expire(profile, "gateway", tmp_path / "p")
    with pytest.raises(SecurityError, match=r"gateway/cert\.pem: expired on"):
        GatewaySettings(secure=bad)
    with pytest.raises(SecurityError, match="not a PEM certificate"):
        (tmp_path / "junk.pem").write_text("junk")
        check_certificate(tmp_path / "junk.pem")


def test_a_robot_without_its_credentials_is_refused_before_connecting(profile):
    with pytest.raises(SecurityError, match="no credentials for role 'robot-stranger'"):
        ZenohPolicyClient("tcp/127.0.0.1:1", robot_id="stranger", secure=profile)


def test_geact_serve_with_a_broken_profile_exits_naming_the_file(tmp_path):
    p = subprocess.run([sys.executable, "-m", "services.cli", "serve", "--preset", "debug", "--secure",
                        str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    said = " ".join((p.stderr + p.stdout).replace("│", " ").split())  # tyro's error box wraps the line
    assert f"{tmp_path}/profile.json: no security profile here" in said
    assert "Traceback" not in p.stderr


# -- the secured stack: served, and every attack refused -----------------------------------------------


def test_secured_stack_serves_http_and_the_zenoh_observation_path(secured_stack, profile):
    r = secured_stack.client.post("/act", json=json_body(robot_id="sim"))
    assert r.status_code == 200, r.text
    with ZenohPolicyClient(secured_stack.ep, timeout=30.0, robot_id="sim", secure=profile) as c:
        assert c.act(observation("sim")).actions.shape[1] == 14


def test_an_open_client_gets_no_answer_from_the_secured_stack(secured_stack):
    with pytest.raises(ServerUnreachable):
        with ZenohPolicyClient(secured_stack.ep, timeout=3.0, robot_id="sim") as c:  # tcp/, no credentials
            c.act(observation("sim"))


def test_every_attack_is_refused_while_the_robot_is_served(secured_stack, profile):
    rows = run_attacks(profile, secured_stack.ep, lambda: secured_stack.client.get("/readyz").json())
    print(markdown(rows))
    assert len(rows) >= 8
    assert [r.name for r in rows if r.accepted] == []
    assert all(r.control in ("-",) or "got 3/3" in r.control or "answered" in r.control for r in rows)


# -- user/password: the other auth, on a hub session ---------------------------------------------------


def test_usrpwd_profile_admits_only_the_right_password(tmp_path):
    root = tmp_path / "pw"
    make_profile(CertsSettings(out=str(root), robots=("sim",), auth="usrpwd"))
    ep = endpoint(free_port())
    bus = Bus(root, ep)
    try:
        hub = zenoh.open(build_config(secured(ZenohSettings(listen=(ep,)), str(root), "gateway")))
        bus.sessions.append(hub)
        assert bus.connected(bus.open("robot-sim")) == 1
        tls = {"root_ca_certificate": str(root / "ca.pem")}
        wrong = dict(bus.profile.session_entries("robot-sim", listening=False))
        for user, pw in (("robot-sim", "not-the-password"), ("intruder", "x")):
            entries = {**explicit_endpoints("peer", connect=(bus.endpoint,)), **wrong,
                       "transport/link/tls": tls, "transport/auth/usrpwd": {"user": user, "password": pw}}
            s = zenoh.open(zenoh_config(entries))
            bus.sessions.append(s)
            assert bus.connected(s) == 0, user
        time.sleep(0.1)
    finally:
        bus.close()
