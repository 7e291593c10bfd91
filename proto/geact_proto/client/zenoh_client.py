"""Zenoh policy client: put the observation on the robot's observation key, read the chunk (or a
WireError) from its action key. No HTTP involved; the same typed failures as HttpPolicyClient.

Sessions are always closed (a session left open with a subscriber hangs the interpreter at exit,
docs/design.md section 3); use the client as a context manager or call close().

Pub/sub cannot refuse a message, so the client asks Zenoh whether any gateway subscribes to its
observation key (the publisher's matching status): with none, `act` raises ServerUnreachable at
once (nothing was sent) instead of waiting out its timeout; if the gateway goes away while a reply
is awaited, it raises ServerUnreachable as soon as that is known.
"""

from __future__ import annotations

import time

from geact_proto.codec import packb, unpackb
from geact_proto.errors import ErrorCode, StageTimeout, ValidationFailure
from geact_proto.keys import action_key, check_robot_id, observation_key
from geact_proto.schemas import ActionChunk, Observation
from geact_proto.schemas._base import raise_if_error
from geact_proto.zconfig import explicit_endpoints, zenoh_config
from geact_proto.zsecurity import SecurityProfile, robot_role, secure_endpoint

# Subscriptions propagate to the gateway asynchronously; an observation put before the gateway
# knows our subscriber would get its reply published to nobody.
SUBSCRIBE_SETTLE_S = 0.3
POLL_S = 0.0005
# How long a publisher may wait to learn of a gateway's subscriber (just connected, or the
# gateway just restarted) before the observation counts as refused.
MATCH_WAIT_S = 1.0
MATCH_EVERY = 64  # while waiting for a reply, look at the matching status every this many polls


class ZenohPolicyClient:
    def __init__(self, endpoint: str, timeout: float = 10.0, robot_id: str = "default", *, mode: str = "peer",
                 secure: str | None = None):
        """`secure`: a security profile folder (geact_proto/zsecurity.py): the link is TLS and the
        robot shows its own robot-<robot_id> credentials; the gateway lets it publish only its own
        observations and receive only its own actions."""
        try:
            import zenoh
        except ImportError as exc:  # the `client` extra
            raise ImportError("ZenohPolicyClient needs eclipse-zenoh: pip install 'geact-proto[client]'") from exc
        if timeout <= 0:
            raise ValidationFailure("timeout", "seconds > 0", timeout)
        if mode not in ("peer", "client"):
            raise ValidationFailure("mode", "peer or client", mode)
        self.robot_id = check_robot_id(robot_id)
        self.endpoint, self.timeout = endpoint, timeout
        # explicit endpoints only: no multicast (absent in Docker and many labs), no gossip
        entries = explicit_endpoints(mode, connect=(endpoint,))
        if secure is not None:  # checked before the session opens: a bad profile names its file
            profile = SecurityProfile.load(secure)
            entries = {**explicit_endpoints(mode, connect=(secure_endpoint(endpoint),)),
                       **profile.session_entries(robot_role(self.robot_id), listening=False)}
        self._session = zenoh.open(zenoh_config(entries))
        self._sub = self._session.declare_subscriber(action_key(self.robot_id), zenoh.handlers.FifoChannel(64))
        self._pub = self._session.declare_publisher(observation_key(self.robot_id))
        time.sleep(SUBSCRIBE_SETTLE_S)

    def _gateway_listens(self, wait_s: float = 0.0) -> bool:
        deadline = time.monotonic() + wait_s
        while True:
            if self._pub.matching_status.matching:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def act(self, observation: Observation, *, return_future: bool = False) -> ActionChunk:
        """One re-plan over Zenoh. Raises the gateway's typed error when it sends one, ServerUnreachable
        when no gateway subscribes (or it leaves before answering), StageTimeout when no chunk arrives
        within `timeout`."""
        while self._sub.handler.try_recv() is not None:  # drop chunks meant for earlier requests
            pass
        body = observation.to_wire()
        body["robot_id"] = self.robot_id
        body["return_future"] = bool(return_future)
        payload = packb(body)
        if not self._gateway_listens(min(MATCH_WAIT_S, self.timeout)):
            raise self._unreachable("no gateway subscribes to", sent=False)
        self._pub.put(payload)
        deadline = time.monotonic() + self.timeout
        polls = 0
        while time.monotonic() < deadline:
            sample = self._sub.handler.try_recv()
            if sample is None:
                polls += 1
                if polls % MATCH_EVERY == 0 and not self._gateway_listens():
                    sample = self._sub.handler.try_recv()  # its reply may have landed just before it left
                    if sample is None:
                        raise self._unreachable("the gateway left before answering on", sent=True)
                else:
                    time.sleep(POLL_S)
                    continue
            doc = unpackb(sample.payload.to_bytes(), field="chunk")
            raise_if_error(doc)
            return ActionChunk.from_wire(doc)
        raise StageTimeout(f"no action chunk on {action_key(self.robot_id)} within {self.timeout} s "
                           f"(is a gateway connected at {self.endpoint}?)", stage="gateway")

    def _unreachable(self, what: str, *, sent: bool):
        from geact_proto.client.http import ServerUnreachable

        return ServerUnreachable(f"{what} {observation_key(self.robot_id)} (Zenoh {self.endpoint}); is the gateway "
                                 f"running?", stage="gateway", code=ErrorCode.UNAVAILABLE, sent=sent)

    def close(self) -> None:
        if getattr(self, "_pub", None) is not None:
            self._pub.undeclare()
            self._pub = None
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> ZenohPolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
