"""The secured bus: a security profile folder (written by `geact certs DIR`) turned into the Zenoh
session settings of one role, and the access-control rules the listening session enforces.

Threat model and deployment: docs/serving.md, "The secured bus". In short: every link is TLS; a peer
proves who it is with a certificate signed by the profile's CA (auth "mtls"; its common name is its
role) or with a user name and password from the profile (auth "usrpwd", over TLS that authenticates
the server); and the session every other one connects to (the gateway under `geact serve`, zenohd in
compose.secure.yaml) denies every message that its access-control rules do not allow, by role:

    robot-<id>      put its own observations; subscribe to its own actions and futures
    worker-<kind>   answer (declare queryables on and reply to) its own stages and health key, hold
                    the liveliness tokens of its own stages
    gateway         query stages and health, watch liveliness, read observations, publish actions
                    and futures (its rules matter only when the listener is a separate router)

A profile is checked when a session is built: a missing file, a certificate that is expired or not
yet valid, or a role the profile has no credentials for fails at start with an error naming the file.
There is no fallback to an open bus.

    DIR/profile.json                 {"format", "auth", "robots": [...], "workers": [...]}
    DIR/ca.pem                       the CA certificate every peer verifies against (ca.key: only
                                     for `geact certs` to issue more; never needed by a session)
    DIR/<role>/cert.pem, key.pem     mtls: the role's certificate (CN = role) and key; the gateway's
                                     also serves the listener (SANs: localhost, 127.0.0.1, --host)
    DIR/<role>/password              usrpwd: the role's password (user name = role)
    DIR/router/cert.pem, key.pem     zenohd's listener certificate (compose.secure.yaml)
    DIR/zenohd.json5                 zenohd's config: this listener, these rules (paths under /certs)
    DIR/users.txt                    usrpwd: the listener's user:password dictionary
"""

from __future__ import annotations

import datetime
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from geact_proto.keys import KEY_PREFIX, check_robot_id
from geact_proto.pipeline import WORKER_KINDS, WORKER_STAGES

FORMAT: Final[str] = "geact-security/1"
PROFILE: Final[str] = "profile.json"
AUTHS: Final[tuple[str, ...]] = ("mtls", "usrpwd")
GATEWAY: Final[str] = "gateway"
# zenohd's certificate in compose.secure.yaml: a listener only, no subject of the rules
ROUTER: Final[str] = "router"


class SecurityError(ValueError):
    """A security profile that cannot be used as it stands; the message names the file."""


def robot_role(robot_id: str) -> str:
    return f"robot-{check_robot_id(robot_id)}"


def worker_role(kind: str) -> str:
    if kind not in WORKER_KINDS:
        raise SecurityError(f"worker kind: expected one of {list(WORKER_KINDS)}, got {kind!r}")
    return f"worker-{kind}"


def secure_endpoint(endpoint: str) -> str:
    """tcp/HOST:PORT -> tls/HOST:PORT (tls/ as it is): the secured bus has no clear-text link."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise SecurityError(f"endpoint: the secured bus runs on tls/ (a tcp/ endpoint is switched to tls/), "
                            f"got {endpoint!r}")
    return f"tls/{rest}"


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys}


def role_rules(role: str) -> list[dict]:
    """The allow rules of one role (everything else is denied). Ingress: what the role may send to
    the listener; egress: what the listener may forward to it (queries, samples and the
    declarations a publisher or a querier needs to know that someone listens)."""
    p = KEY_PREFIX
    if role.startswith("robot-"):
        rid = check_robot_id(role[len("robot-"):], "role")
        own = [f"{p}/robots/{rid}/actions", f"{p}/robots/{rid}/futures"]
        return [_rule(f"{role}:in-put", "ingress", ["put"], [f"{p}/robots/{rid}/observations"]),
                _rule(f"{role}:in-sub", "ingress", ["declare_subscriber"], own),
                _rule(f"{role}:out-put", "egress", ["put"], own),
                # the gateway's subscriber on every robot's observations: the robot's publisher
                # learns that a gateway listens (its matching status) and only then sends
                _rule(f"{role}:out-sub", "egress", ["declare_subscriber"], [f"{p}/robots/*/observations"])]
    if role.startswith("worker-"):
        kind = role[len("worker-"):]
        if kind not in WORKER_STAGES:
            raise SecurityError(f"role {role!r}: expected worker-<kind> with a kind of {list(WORKER_KINDS)}")
        stages = [s.value for s in WORKER_STAGES[kind]]
        answer = [f"{p}/stages/{s}/*" for s in stages] + [f"{p}/health/*"]
        alive = [f"{p}/alive/{s}/*" for s in stages]
        return [_rule(f"{role}:in-answer", "ingress", ["declare_queryable", "reply"], answer),
                _rule(f"{role}:in-alive", "ingress", ["liveliness_token"], alive),
                _rule(f"{role}:out-query", "egress", ["query"], answer),
                _rule(f"{role}:out-alive", "egress", ["declare_liveliness_subscriber", "liveliness_query"], alive)]
    if role == GATEWAY:
        stages, alive = [f"{p}/stages/**", f"{p}/health/*"], [f"{p}/alive/**"]
        obs, out = [f"{p}/robots/*/observations"], [f"{p}/robots/*/actions", f"{p}/robots/*/futures"]
        return [_rule(f"{role}:in-query", "ingress", ["query"], stages),
                _rule(f"{role}:in-alive", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], alive),
                _rule(f"{role}:in-sub", "ingress", ["declare_subscriber"], obs),
                _rule(f"{role}:in-put", "ingress", ["put"], out),
                _rule(f"{role}:out-reply", "egress", ["reply", "declare_queryable"], stages),
                _rule(f"{role}:out-alive", "egress", ["liveliness_token"], alive),
                _rule(f"{role}:out-put", "egress", ["put"], obs),
                _rule(f"{role}:out-sub", "egress", ["declare_subscriber"], out)]
    raise SecurityError(f"role: expected gateway, worker-<kind> or robot-<id>, got {role!r}")


@dataclass(frozen=True)
class SecurityProfile:
    """A `geact certs` folder. `load` checks its profile.json; `session_entries` checks the files of
    the one role a session uses."""

    root: Path
    auth: str
    robots: tuple[str, ...]
    workers: tuple[str, ...]

    @classmethod
    def load(cls, root: str | Path) -> SecurityProfile:
        root = Path(root).resolve()
        path = root / PROFILE
        if not path.is_file():
            raise SecurityError(f"{path}: no security profile here (make one with `geact certs {root}`)")
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SecurityError(f"{path}: cannot read it as JSON ({e})") from e
        if doc.get("format") != FORMAT:
            raise SecurityError(f"{path}: format expected {FORMAT!r}, got {doc.get('format')!r}")
        if doc.get("auth") not in AUTHS:
            raise SecurityError(f"{path}: auth expected one of {list(AUTHS)}, got {doc.get('auth')!r}")
        robots = tuple(check_robot_id(r, f"{path}: robots[]") for r in doc.get("robots", []))
        workers = tuple(doc.get("workers", []))
        for k in workers:
            worker_role(k)
        prof = cls(root, doc["auth"], robots, workers)
        prof._file(prof.root / "ca.pem", certificate=True)
        return prof

    @property
    def roles(self) -> tuple[str, ...]:
        return (GATEWAY, *map(worker_role, self.workers), *map(robot_role, self.robots))

    # -- checks ------------------------------------------------------------------------------------

    def _file(self, path: Path, certificate: bool = False) -> str:
        if not path.is_file():
            raise SecurityError(f"{path}: missing (the security profile {self.root} is incomplete; "
                                f"`geact certs {self.root}` writes it)")
        if certificate:
            check_certificate(path)
        return str(path)

    def _role_dir(self, role: str) -> Path:
        if role not in self.roles:
            raise SecurityError(f"{self.root / PROFILE}: no credentials for role {role!r} (it has "
                                f"{list(self.roles)}; add it with `geact certs {self.root} --robot ID`)")
        return self.root / role

    # -- what a session needs ------------------------------------------------------------------------

    def session_entries(self, role: str, listening: bool) -> dict[str, object]:
        """(json5 path -> value) to add to a session of `role`: TLS, its credentials and, when it
        listens (it is the hub the others connect to), the access control of every role."""
        d = self._role_dir(role)
        tls: dict[str, object] = {"root_ca_certificate": self._file(self.root / "ca.pem", certificate=True)}
        out: dict[str, object] = {}
        if self.auth == "mtls":
            cert, key = self._file(d / "cert.pem", certificate=True), self._file(d / "key.pem")
            tls["enable_mtls"] = True
            tls.update(connect_certificate=cert, connect_private_key=key)
            if listening:
                tls.update(listen_certificate=cert, listen_private_key=key)
        else:
            user = {"user": role, "password": Path(self._file(d / "password")).read_text().strip()}
            if listening:
                gw = self.root / GATEWAY
                tls.update(listen_certificate=self._file(gw / "cert.pem", certificate=True),
                           listen_private_key=self._file(gw / "key.pem"))
                user["dictionary_file"] = self._file(self.root / "users.txt")
            out["transport/auth/usrpwd"] = user
        out["transport/link/tls"] = tls
        if listening:
            out["access_control"] = self.access_control()
        return out

    def access_control(self) -> dict:
        """Zenoh's access_control section: default deny, each role's rules for its subject (its
        certificate's common name, or its user name)."""
        field = "cert_common_names" if self.auth == "mtls" else "usernames"
        rules, subjects, policies = [], [], []
        for role in self.roles:
            rs = role_rules(role)
            rules += rs
            subjects.append({"id": role, field: [role]})
            policies.append({"id": role, "rules": [r["id"] for r in rs], "subjects": [role]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}


def check_certificate(path: Path, now: datetime.datetime | None = None) -> None:
    """A PEM certificate that parses and is valid now; else SecurityError naming the file. Zenoh
    would only refuse the handshake later, with a log line the operator may never see."""
    try:
        from cryptography import x509
    except ImportError as e:  # the `secure` extra
        raise SecurityError(f"{path}: checking certificates needs the cryptography package "
                            f"(pip install 'geact-proto[secure]')") from e
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError) as e:
        raise SecurityError(f"{path}: not a PEM certificate ({e})") from e
    now = now or datetime.datetime.now(datetime.timezone.utc)
    if now < cert.not_valid_before_utc:
        raise SecurityError(f"{path}: not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
    if now > cert.not_valid_after_utc:
        raise SecurityError(f"{path}: expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC "
                            f"(`geact certs DIR` on its profile re-issues it)")
