"""The command-line form of geact_proto.zconfig.ZenohSettings. geact_proto is below geact_server, so
ZenohSettings cannot carry `option()` hints itself: `zenoh_fields(...)` is the `fields=` of a field
that nests it (geact_server/dataclass_cli.py), for `geact worker` and `geact gateway` to spell its
flags each their own way. Endpoint lists are comma-separated on the command line."""

from __future__ import annotations

from geact_proto.zconfig import split_endpoints

from geact_server.dataclass_cli import not_cli, option

TUNED = "one tuning for every geact process, set in code (geact_proto/zconfig.py says why), not per deployment"


def join_endpoints(endpoints: tuple[str, ...]) -> str:
    return ",".join(endpoints)


def zenoh_fields(*, listen: str, connect: str, listen_flag: str = "--listen") -> dict:
    """The flags of a nested ZenohSettings: `listen_flag` and --connect (comma-separated endpoints,
    with these help texts) and --mode; the transport tuning has none."""
    endpoints = dict(cli_type=str, parse=split_endpoints, unparse=join_endpoints)
    return {
        "mode": option(help="Zenoh mode"),  # its choices come from its Literal type
        "listen": option(help=listen, flag=listen_flag, **endpoints),
        "connect": option(help=connect, **endpoints),
        "shm_pool_bytes": not_cli(why=TUNED),
        "shared_memory": not_cli(why=TUNED),
        "retry_init_ms": not_cli(why=TUNED),
        "retry_max_ms": not_cli(why=TUNED),
    }
