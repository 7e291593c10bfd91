"""The services' name for the Zenoh session builder, which lives in geact_proto.zconfig (the
robot's Zenoh client uses it too). Kept so `from services.zconfig import ...` goes on working."""

from geact_proto.zconfig import (
    DEFAULT_ENDPOINT,
    SHM_POOL_BYTES,
    SWITCH_INTERVAL_S,
    Mode,
    ZenohSettings,
    build_config,
    config_dict,
    explicit_endpoints,
    open_session,
    zenoh_config,
)

__all__ = ["DEFAULT_ENDPOINT", "SHM_POOL_BYTES", "SWITCH_INTERVAL_S", "Mode", "ZenohSettings", "build_config",
           "config_dict", "explicit_endpoints", "open_session", "zenoh_config"]
