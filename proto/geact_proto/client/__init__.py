"""Policy clients a robot uses to talk to a GE-Act gateway (the `client` extra: httpx, eclipse-zenoh).

Importing this package pulls in nothing beyond geact_proto itself; httpx and zenoh are imported when a
client is constructed, so `import geact_proto` stays numpy + msgpack + pydantic (docs/design.md section 5.4).
"""

from geact_proto.client.http import HttpPolicyClient, ServerUnreachable
from geact_proto.client.zenoh_client import ZenohPolicyClient

__all__ = ["HttpPolicyClient", "ServerUnreachable", "ZenohPolicyClient"]
