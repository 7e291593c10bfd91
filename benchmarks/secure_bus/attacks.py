"""Attacks on a running secured stack (`geact serve --secure DIR`), each with its positive control.

Every case opens real Zenoh sessions against the stack's listener with the credentials an attacker
could hold (none, another CA's, an expired one, a clear-text link, another robot's or another
worker's own valid certificate) and counts what the stack accepted: connections, samples delivered,
observations answered, queries answered, fake workers the gateway would route to. The secured bus
passes when every count is 0 while the controls (the legitimate robot driving the same stack at the
same time) still get their chunks. docs/serving.md, "The secured bus", has the table.
"""

from __future__ import annotations

import datetime
import json
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geact_proto import IMAGE_SIZE, get_embodiment
from geact_proto.client import ZenohPolicyClient
from geact_proto.codec import packb
from geact_proto.schemas import Observation
from geact_proto.zconfig import explicit_endpoints, zenoh_config
from geact_proto.zsecurity import SecurityProfile, robot_role, secure_endpoint, worker_role

P = "geact/v1"
SETTLE_S = 1.5  # a TLS handshake and the declarations it carries, on a loaded 2-core machine


@dataclass(frozen=True)
class AttackResult:
    name: str
    attacker: str  # the credentials it holds
    tried: str
    accepted: int  # what got through: 0 passes
    control: str  # what the legitimate robot got meanwhile


def observation(robot_id: str, seed: int = 0) -> Observation:
    emb = get_embodiment("aloha")
    rng = np.random.default_rng(seed)
    return Observation(embodiment="aloha", instruction="pick up the red cube with the left arm", robot_id=robot_id,
                       images={v: rng.integers(0, 256, (*IMAGE_SIZE, 3), dtype=np.uint8) for v in emb.views},
                       state=np.zeros(emb.dof, np.float32))


class Bus:
    """Raw sessions on the stack's listener with chosen credentials (no geact checks in the way: an
    attacker builds its own config)."""

    def __init__(self, profile_dir: str | Path, endpoint: str):
        self.profile = SecurityProfile.load(profile_dir)
        self.endpoint = secure_endpoint(endpoint)
        self.sessions: list = []
        self.tmp = Path(tempfile.mkdtemp(prefix="geact-attacks-"))

    def open(self, role: str | None = None, *, tls: dict | None = None, endpoint: str | None = None):
        import zenoh

        entries = dict(explicit_endpoints("peer", connect=(endpoint or self.endpoint,)))
        if role is not None:
            entries.update(self.profile.session_entries(role, listening=False))
        if tls is not None:
            entries["transport/link/tls"] = tls
        s = zenoh.open(zenoh_config(entries))
        self.sessions.append(s)
        return s

    def connected(self, session) -> int:
        deadline = time.monotonic() + SETTLE_S
        while time.monotonic() < deadline:
            n = len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))
            if n:
                return n
            time.sleep(0.05)
        return 0

    def close(self) -> None:
        for s in self.sessions:
            try:
                s.close()
            except Exception:
                pass
        shutil.rmtree(self.tmp, ignore_errors=True)


def _foreign_credentials(tmp: Path, cn: str, *, expired_by: Path | None = None) -> dict:
    """TLS settings of a certificate with common name `cn`: signed by a fresh CA of the attacker's
    (default), or by the profile's own CA (`expired_by`: its folder) but expired yesterday."""
    from services.certs import _CA, _write_cert, _write_key

    d = tmp / f"{cn}-{'expired' if expired_by else 'foreign'}"
    d.mkdir(parents=True, exist_ok=True)
    if expired_by is None:
        ca, _ = _CA.open_or_create(d, 30, 0)
        key, cert = ca.issue(cn, (), 30)
    else:
        shutil.copy(expired_by / "ca.pem", d / "ca.pem")
        shutil.copy(expired_by / "ca.key", d / "ca.key")
        ca, _ = _CA.open_or_create(d, 30, 0)
        now = datetime.datetime.now(datetime.timezone.utc)
        key, cert = ca.issue(cn, (), 1, not_after=now - datetime.timedelta(days=1))
    _write_key(d / "key.pem", key)
    _write_cert(d / "cert.pem", cert)
    return {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
            "connect_certificate": str(d / "cert.pem"), "connect_private_key": str(d / "key.pem")}


class _Counter:
    def __init__(self):
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def __len__(self) -> int:
        with self.lock:
            return len(self.keys)


def run_attacks(profile_dir: str | Path, endpoint: str, readyz: Callable[[], dict], victim: str = "sim",
                attacker: str = "r2", calls: int = 3) -> list[AttackResult]:
    """`readyz()`: the gateway's GET /readyz document (its live workers per stage). `victim` and
    `attacker` are robot ids of the profile. Each case's control: the victim's own chunks."""
    bus = Bus(profile_dir, endpoint)
    prof = bus.profile
    for rid in (victim, attacker):
        if rid not in prof.robots:
            raise ValueError(f"{prof.root}: robot {rid!r} has no credentials (geact certs {prof.root} --robot {rid})")
    out: list[AttackResult] = []
    try:
        def drive(n: int = calls) -> str:
            got, errors = 0, []
            with ZenohPolicyClient(endpoint, timeout=30.0, robot_id=victim, secure=str(prof.root)) as c:
                for i in range(n):
                    try:
                        got += c.act(observation(victim, i)).actions.shape[0] > 0
                    except Exception as e:  # e.g. a fake worker's reply reached the chain: the attack worked
                        errors.append(f"{type(e).__name__}: {e}"[:120])
            return f"robot-{victim} got {got}/{n} chunks" + (f" ({errors[0]})" if errors else "")

        # 1-4: who may connect at all
        ca = str(prof.root / "ca.pem")
        cases = [("no client certificate", "the CA certificate only", {"root_ca_certificate": ca, "enable_mtls": True}),
                 ("a certificate of another CA", f"robot-{victim} signed by its own CA",
                  _foreign_credentials(bus.tmp, f"robot-{victim}")),
                 ("an expired certificate of the right CA", f"robot-{victim}, expired yesterday",
                  _foreign_credentials(bus.tmp, f"robot-{victim}", expired_by=prof.root))]
        for name, who, tls in cases:
            n = bus.connected(bus.open(tls=tls))
            out.append(AttackResult(name, who, "open a session on the listener", n, "-"))
        plain = bus.open(endpoint="tcp/" + bus.endpoint.split("/", 1)[1])
        out.append(AttackResult("clear text to the TLS port", "none", "open a tcp/ session", bus.connected(plain), "-"))

        # 5-7, 11: what a robot with valid credentials of its own may read and write
        spy = bus.open(robot_role(attacker))
        own_actions = _Counter()
        spy.declare_subscriber(f"{P}/robots/{victim}/actions", own_actions)
        everything = _Counter()
        spy.declare_subscriber(f"{P}/**", everything)
        worker = bus.open(worker_role("svp"))
        worker_reads = _Counter()
        worker.declare_subscriber(f"{P}/robots/**", worker_reads)
        time.sleep(SETTLE_S)
        control = drive()
        foreign = [k for k in everything.keys if f"/robots/{attacker}/" not in k]
        out.append(AttackResult("read another robot's actions", f"robot-{attacker}",
                                f"subscribe to robots/{victim}/actions", len(own_actions), control))
        out.append(AttackResult("read the whole bus", f"robot-{attacker}", f"subscribe to {P}/**", len(foreign),
                                control))
        out.append(AttackResult("a worker reads the robots' traffic", "worker-svp", "subscribe to robots/**",
                                len(worker_reads), control))

        victim_sub = bus.open(robot_role(victim))
        answers = _Counter()
        victim_sub.declare_subscriber(f"{P}/robots/{victim}/actions", answers)
        time.sleep(SETTLE_S)
        for i in range(calls):
            spy.put(f"{P}/robots/{victim}/observations", packb(observation(victim, i).to_wire()))
        time.sleep(3.0)
        out.append(AttackResult("act as another robot", f"robot-{attacker}",
                                f"put observations on robots/{victim}/observations", len(answers),
                                "the same put by the robot itself is answered (the Zenoh path control above)"))

        # 8-10: who may serve or call a stage
        served = _Counter()

        def fake(query) -> None:
            served(query)
            query.reply(query.key_expr, b"\x00")

        idm = bus.open(worker_role("idm"))
        held = [spy.declare_queryable(f"{P}/stages/plan/fake-{attacker}", fake),  # a dropped token is undeclared:
                spy.liveliness().declare_token(f"{P}/alive/plan/fake-{attacker}"),  # hold them all
                idm.declare_queryable(f"{P}/stages/plan/fake-idm", fake),
                idm.liveliness().declare_token(f"{P}/alive/plan/fake-idm")]
        time.sleep(SETTLE_S)
        live = json.dumps(readyz().get("workers", {}))
        control = drive()
        out.append(AttackResult("pose as a worker", f"robot-{attacker}", "declare a plan queryable + liveliness token",
                                live.count(f"fake-{attacker}") + sum(f"fake-{attacker}" in k for k in served.keys),
                                control))
        out.append(AttackResult("serve another worker's stage", "worker-idm", "declare a plan queryable + token",
                                live.count("fake-idm") + sum("fake-idm" in k for k in served.keys), control))
        caller = bus.open(robot_role(attacker))  # a session of its own: spy's fake queryable would answer spy
        time.sleep(SETTLE_S)
        replies = sum(r.ok is not None for key in (f"{P}/stages/**", f"{P}/health/*")
                      for r in caller.get(key, timeout=2.0))
        del held
        out.append(AttackResult("call the workers directly", f"robot-{attacker}", "get stages/** and health/*",
                                replies, "-"))
    finally:
        bus.close()
    return out


def markdown(rows: list[AttackResult]) -> str:
    lines = ["| # | attack | attacker holds | tried | accepted | control |", "|---:|---|---|---|---:|---|"]
    lines += [f"| {i} | {r.name} | {r.attacker} | {r.tried} | {r.accepted} | {r.control} |"
              for i, r in enumerate(rows, 1)]
    return "\n".join(lines)
