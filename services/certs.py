"""`geact certs DIR`: a security profile for the secured bus (geact_proto/zsecurity.py): a CA, one
certificate per role (the gateway, each worker kind, each robot, zenohd), or per-role passwords,
profile.json and zenohd's config with the access-control rules.

For a test or a lab: the CA key is written beside the CA (DIR/ca.key, mode 0600) so the same command
can issue more roles later; a site with its own PKI signs the same common names with it instead.
Run again on an existing folder it keeps the CA and every certificate still valid for --renew-days,
adds the robots given, and re-issues what is missing or about to expire. Keys are ECDSA P-256, written
0600 through a temporary file and a rename (geact_proto/atomic.py): a killed run leaves whole files.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from tyro.conf import Positional, UseAppendAction, arg

from geact_proto import WORKER_KINDS
from geact_proto.atomic import replace_bytes, replace_text
from geact_proto.keys import check_robot_id
from geact_proto.zsecurity import AUTHS, FORMAT, GATEWAY, PROFILE, ROUTER, SecurityProfile, robot_role, worker_role

from geact_server.tyro_cli import bounded, one_of

# Where compose.secure.yaml mounts the profile inside zenohd's container.
ROUTER_MOUNT = "/certs"


@dataclass(frozen=True)
class CertsSettings:
    """`geact certs`'s command line (tyro)."""

    out: Annotated[str, Positional, arg(metavar="DIR")]
    """the profile folder (created, or extended)"""
    robots: Annotated[tuple[str, ...], UseAppendAction, arg(name="robot")] = ("sim",)
    """a robot id to issue credentials for; those already in the profile are kept"""
    hosts: Annotated[tuple[str, ...], UseAppendAction, arg(name="host")] = ()
    """a DNS name or IP the gateway/router is reached at besides localhost and 127.0.0.1"""
    auth: Annotated[str, one_of(AUTHS)] = "mtls"
    """mtls: each peer shows its own certificate; usrpwd: user name and password over server-authenticated TLS"""
    days: Annotated[int, bounded(int, lo=1)] = 365
    """validity of new certificates"""
    renew_days: Annotated[int, bounded(int, lo=0)] = 14
    """re-issue certificates that expire within this many days"""
    listen: str = "tls/0.0.0.0:7447"
    """zenohd.json5's listener (compose.secure.yaml)"""

    def __post_init__(self) -> None:
        for r in self.robots:
            check_robot_id(r, "--robot")


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    replace_bytes(path, pem)
    os.chmod(path, 0o600)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    replace_bytes(path, cert.public_bytes(serialization.Encoding.PEM))


def _still_valid(path: Path, renew_days: int) -> bool:
    from cryptography import x509

    if not path.is_file():
        return False
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError:
        return False
    now = datetime.datetime.now(datetime.timezone.utc)
    return cert.not_valid_before_utc <= now and cert.not_valid_after_utc - datetime.timedelta(days=renew_days) > now


@dataclass
class _CA:
    key: object
    cert: object

    @classmethod
    def open_or_create(cls, root: Path, days: int, renew_days: int) -> tuple[_CA, bool]:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec

        if (root / "ca.key").is_file() and _still_valid(root / "ca.pem", renew_days):
            key = serialization.load_pem_private_key((root / "ca.key").read_bytes(), None)
            return cls(key, x509.load_pem_x509_certificate((root / "ca.pem").read_bytes())), False
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        usage = x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                              key_encipherment=False, data_encipherment=False, key_agreement=False,
                              encipher_only=False, decipher_only=False)
        cert = (x509.CertificateBuilder().subject_name(_name("geact-ca")).issuer_name(_name("geact-ca"))
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=max(days, 2 * renew_days + 1)))
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(usage, critical=True)
                .sign(key, hashes.SHA256()))
        _write_key(root / "ca.key", key)
        _write_cert(root / "ca.pem", cert)
        return cls(key, cert), True

    def issue(self, role: str, hosts: tuple[str, ...], days: int, not_after: datetime.datetime | None = None):
        """-> (key, certificate) with CN = role; SANs: localhost, 127.0.0.1 and `hosts` (the listener's
        name is checked on connect; a client certificate carries the same, harmlessly)."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID

        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        sans: list = []
        for h in ("localhost", "127.0.0.1", *hosts):
            try:
                sans.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                sans.append(x509.DNSName(h))
        not_after = not_after or now + datetime.timedelta(days=days)
        cert = (x509.CertificateBuilder().subject_name(_name(role)).issuer_name(self.cert.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(min(now - datetime.timedelta(minutes=5), not_after - datetime.timedelta(days=1)))
                .not_valid_after(min(not_after, self.cert.not_valid_after_utc))
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(self.key, hashes.SHA256()))
        return key, cert


def router_config(profile: SecurityProfile, listen: str, mount: str = ROUTER_MOUNT) -> dict:
    """zenohd's config (JSON is JSON5): listen on tls, scouting off, the profile's rules, its files
    under `mount` (where compose.secure.yaml mounts the profile)."""
    tls: dict[str, object] = {"root_ca_certificate": f"{mount}/ca.pem",
                              "listen_certificate": f"{mount}/{ROUTER}/cert.pem",
                              "listen_private_key": f"{mount}/{ROUTER}/key.pem"}
    transport: dict[str, object] = {"link": {"tls": tls}}
    if profile.auth == "mtls":
        tls["enable_mtls"] = True
    else:
        transport["auth"] = {"usrpwd": {"dictionary_file": f"{mount}/users.txt"}}
    return {"mode": "router", "listen": {"endpoints": [listen]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": transport, "access_control": profile.access_control()}


def make_profile(s: CertsSettings) -> dict:
    """Write (or extend) the profile folder; -> what was issued and kept, for the summary line."""
    root = Path(s.out).resolve()
    root.mkdir(parents=True, exist_ok=True)
    old = json.loads((root / PROFILE).read_text()) if (root / PROFILE).is_file() else {}
    if old and old.get("auth") != s.auth:
        raise ValueError(f"{root / PROFILE}: auth {old.get('auth')!r}, this command gives {s.auth!r} (use another "
                         f"folder, or delete this one)")
    robots = tuple(dict.fromkeys([*old.get("robots", []), *s.robots]))
    ca, new_ca = _CA.open_or_create(root, s.days, s.renew_days)
    roles = (GATEWAY, ROUTER, *map(worker_role, WORKER_KINDS), *map(robot_role, robots))
    issued, kept = [], []
    users = []
    for role in roles:
        d = root / role
        d.mkdir(exist_ok=True)
        if new_ca or not _still_valid(d / "cert.pem", s.renew_days) or not (d / "key.pem").is_file():
            key, cert = ca.issue(role, s.hosts, s.days)
            _write_key(d / "key.pem", key)
            _write_cert(d / "cert.pem", cert)
            issued.append(role)
        else:
            kept.append(role)
        if s.auth == "usrpwd" and role != ROUTER:
            if not (d / "password").is_file():
                replace_text(d / "password", secrets.token_urlsafe(24) + "\n")
                os.chmod(d / "password", 0o600)
            users.append(f"{role}:{(d / 'password').read_text().strip()}")
    if s.auth == "usrpwd":
        replace_text(root / "users.txt", "\n".join(users) + "\n")
        os.chmod(root / "users.txt", 0o600)
    doc = {"format": FORMAT, "auth": s.auth, "robots": list(robots), "workers": list(WORKER_KINDS)}
    replace_text(root / PROFILE, json.dumps(doc, indent=1) + "\n")
    profile = SecurityProfile.load(root)
    replace_text(root / "zenohd.json5", json.dumps(router_config(profile, s.listen), indent=1) + "\n")
    return {"dir": str(root), "auth": s.auth, "issued": issued, "kept": kept, "robots": list(robots),
            "new_ca": new_ca}
