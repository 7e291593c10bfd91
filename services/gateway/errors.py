"""Error envelope -> HTTP status: the one table (docs/serving.md repeats it for people)."""

from __future__ import annotations

from geact_proto import ErrorCode, ProtocolError, WireError

HTTP_STATUS: dict[ErrorCode, int] = {
    ErrorCode.INVALID_ARGUMENT: 422,
    ErrorCode.UNKNOWN_EMBODIMENT: 422,
    ErrorCode.PAYLOAD_TOO_LARGE: 413,
    ErrorCode.UNSUPPORTED_MEDIA: 415,
    ErrorCode.UNAUTHENTICATED: 401,
    ErrorCode.NOT_FOUND: 404,
    ErrorCode.METHOD_NOT_ALLOWED: 405,
    ErrorCode.REQUEST_TIMEOUT: 408,
    ErrorCode.UNAVAILABLE: 503,
    ErrorCode.TIMEOUT: 503,
    ErrorCode.PROTOCOL_MISMATCH: 400,
    ErrorCode.INTERNAL: 500,
}


def status_of(err: ProtocolError) -> int:
    return HTTP_STATUS.get(err.envelope.code, 500)


def error_body(err: BaseException) -> dict:
    """{"error": {code, message, stage, field, expected, received}}: the same envelope as a worker's."""
    return {"error": WireError.from_exception(err).error.model_dump(mode="json")}
