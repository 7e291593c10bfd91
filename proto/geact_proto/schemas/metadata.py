"""GET /metadata: what a client needs to talk to this gateway without reading its code.

openpi sends a metadata frame on connect; we serve the same facts over HTTP, plus the Zenoh key
templates so a robot can switch to pub/sub delivery without configuration.
"""

from __future__ import annotations

from geact_proto.constants import DENSE_ACTIONS, DT, EXECUTE_N, IMAGE_SIZE, PROTOCOL_VERSION, SPARSE_ACTIONS
from geact_proto.embodiments import EMBODIMENT_REGISTRY
from geact_proto.keys import ACTION_KEY_TEMPLATE, FUTURES_KEY_TEMPLATE, OBSERVATION_KEY_TEMPLATE
from geact_proto.schemas._base import WireModel, WirePart
from geact_proto.schemas._types import Protocol


class EmbodimentInfo(WirePart):
    dof: int
    views: tuple[str, ...]  # view-slot order


class ChunkInfo(WirePart):
    dense: int
    sparse: int
    execute_n: int
    dt: float


class Metadata(WireModel):
    """All fields are plain values, so `to_wire()` is also the JSON body."""

    protocol: Protocol  # a client checks this first (_fields.check_protocol)
    embodiments: dict[str, EmbodimentInfo]
    image_size: tuple[int, int]  # (H, W)
    chunk: ChunkInfo
    action_key: str  # template with a literal {robot_id}
    observation_key: str
    model: str
    futures_key: str = FUTURES_KEY_TEMPLATE  # predicted frames of chunks asked with return_future

    @classmethod
    def default(cls, *, model: str, action_key: str = ACTION_KEY_TEMPLATE,
                observation_key: str = OBSERVATION_KEY_TEMPLATE, execute_n: int = EXECUTE_N,
                dt: float = DT) -> "Metadata":
        """Metadata built from the constants and the embodiment registry; `execute_n` and `dt` are
        the served model's (its schedule may differ from the paper's 30 at 30 Hz)."""
        return cls(
            protocol=PROTOCOL_VERSION,
            embodiments={name: EmbodimentInfo(dof=e.dof, views=e.views) for name, e in EMBODIMENT_REGISTRY.items()},
            image_size=IMAGE_SIZE,
            chunk=ChunkInfo(dense=DENSE_ACTIONS, sparse=SPARSE_ACTIONS, execute_n=execute_n, dt=dt),
            action_key=action_key, observation_key=observation_key, model=model, futures_key=FUTURES_KEY_TEMPLATE)
