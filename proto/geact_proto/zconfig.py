"""Zenoh session configuration: one builder for every process (gateway, workers, launcher, the
Zenoh policy client, tests). zenoh itself is imported only when a config is built, so importing
this module keeps `geact_proto` light.

Why each setting (docs/design.md section 3, "Serving facts"):
  * peer mode with multicast AND gossip scouting off: Docker and many lab networks have no
    multicast, and gossip would make peers discover (and dial) each other's ephemeral ports;
    explicit `tcp/127.0.0.1:PORT` endpoints make the topology exactly what was asked for;
  * `connect/timeout_ms = -1` with `exit_on_failure = false`: a worker started before the gateway
    (or one whose gateway restarts) keeps retrying in the background instead of failing open;
  * the shared-memory pool is raised to 128 MiB so 10 MB payloads (decoded frames, paper-size
    VLM states) take the zero-copy path instead of falling back to the TCP copy;
  * `mode: router` lets a plain Python session stand in for zenohd locally (no zenohd is
    installable here); compose.yaml uses the official router image instead.

A robot's ZenohPolicyClient takes only the first point (`explicit_endpoints`): it dials one
gateway, keeps zenoh's own connect defaults and does not size a shared-memory pool.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

from geact_proto.zsecurity import SecurityProfile, secure_endpoint

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
SHM_POOL_BYTES = 128 * 1024 * 1024
# A busy pure-Python thread (the batcher, uvicorn) otherwise holds the GIL for 5 ms slices and
# inflates a 0.3 ms Zenoh round trip to ~10 ms (measured, docs/design.md section 3).
SWITCH_INTERVAL_S = 0.0005

Mode = Literal["peer", "router", "client"]


def split_endpoints(text: str | None) -> tuple[str, ...]:
    """'tcp/a:1, tcp/b:2' -> ('tcp/a:1', 'tcp/b:2'); '' or None -> (): the command line's form."""
    return tuple(x.strip() for x in (text or "").split(",") if x.strip())


@dataclass(frozen=True)
class ZenohSettings:
    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    shm_pool_bytes: int = SHM_POOL_BYTES
    shared_memory: bool = True
    retry_init_ms: int = 200  # reconnect quickly when a peer (the gateway) comes back
    retry_max_ms: int = 1000
    # The secured bus (geact_proto/zsecurity.py): TLS links, this role's credentials and, on a
    # session that listens, the access control of every role. None: the open bus.
    security: SecurityProfile | None = None
    role: str | None = None

    def __post_init__(self) -> None:
        if (self.security is None) != (self.role is None):
            raise ValueError(f"ZenohSettings: security and role go together, got security "
                             f"{self.security and self.security.root} and role {self.role!r}")
        if self.mode not in ("peer", "router", "client"):
            raise ValueError(f"ZenohSettings.mode: expected 'peer', 'router' or 'client', got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if not isinstance(ep, str) or "/" not in ep:
                raise ValueError(f"ZenohSettings: an endpoint looks like 'tcp/127.0.0.1:7447', got {ep!r}")
        if self.mode == "client" and not self.connect:
            raise ValueError("ZenohSettings: mode 'client' needs at least one connect endpoint")
        if self.shm_pool_bytes < 1 << 20:
            raise ValueError(f"ZenohSettings.shm_pool_bytes: expected >= 1 MiB, got {self.shm_pool_bytes}")

    @classmethod
    def from_strings(cls, listen: str | None = None, connect: str | None = None, mode: str = "peer") -> ZenohSettings:
        """Comma-separated endpoint lists, as the CLI takes them."""
        return cls(mode=mode, listen=split_endpoints(listen), connect=split_endpoints(connect))  # type: ignore[arg-type]


def secured(s: ZenohSettings, profile_dir: str | None, role: str) -> ZenohSettings:
    """`s` on the secured bus as `role` when a profile folder is given (`--secure DIR`), else `s`.
    The profile is loaded and checked here, so a process fails at start, naming the bad file."""
    if profile_dir is None:
        return s
    out = dataclasses.replace(s, security=SecurityProfile.load(profile_dir), role=role)
    config_dict(out)  # the role's own files too (certificate, key, password), now
    return out


def explicit_endpoints(mode: str, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> dict[str, object]:
    """What every geact session shares (json5 path -> value): these endpoints and no others, with
    multicast and gossip scouting off."""
    return {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
    }


def config_dict(s: ZenohSettings) -> dict[str, object]:
    """The settings as (json5 path -> value), also used by tests and the docs. With a security
    profile every endpoint is tls/ and the profile's files are checked here, before any session."""
    listen, connect = s.listen, s.connect
    if s.security is not None:
        listen, connect = tuple(map(secure_endpoint, listen)), tuple(map(secure_endpoint, connect))
    out: dict[str, object] = {
        **explicit_endpoints(s.mode, listen, connect),
        "transport/shared_memory/enabled": s.shared_memory,
        "transport/shared_memory/transport_optimization/pool_size": s.shm_pool_bytes,
    }
    if s.connect:
        out["connect/timeout_ms"] = -1
        out["connect/exit_on_failure"] = False
        out["connect/retry"] = {"period_init_ms": s.retry_init_ms, "period_max_ms": s.retry_max_ms,
                                "period_increase_factor": 2}
    if s.security is not None:
        out.update(s.security.session_entries(s.role, listening=bool(listen)))
    return out


def zenoh_config(entries: dict[str, object]):
    """A zenoh.Config from (json5 path -> value) entries."""
    import zenoh

    cfg = zenoh.Config()
    for path, value in entries.items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


def build_config(s: ZenohSettings):
    return zenoh_config(config_dict(s))


@contextmanager
def open_session(s: ZenohSettings) -> Iterator[object]:
    """A session that is always closed: an unclosed session with declared entities hangs the
    interpreter at exit (docs/design.md section 3)."""
    import zenoh

    sys.setswitchinterval(SWITCH_INTERVAL_S)
    session = zenoh.open(build_config(s))
    try:
        yield session
    finally:
        session.close()
