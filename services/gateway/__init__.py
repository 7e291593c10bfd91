"""The HTTP + Zenoh front door: POST /act, readiness, metadata, metrics, Zenoh-native robots.

`create_app` is imported on first use, so `services.gateway.settings` (what `geact gateway`'s options
are built from) imports without FastAPI."""

from services.gateway.settings import GatewaySettings, StageTimeouts

__all__ = ["GatewaySettings", "StageTimeouts", "create_app"]


def __getattr__(name: str):
    if name == "create_app":
        from services.gateway.app import create_app

        return create_app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
