"""Receiving a request body, before any parsing: the size cap (413) and the body timeout (408)."""

from __future__ import annotations

import asyncio

from fastapi import Request

from geact_proto import PayloadTooLarge, RequestTimeout


async def read_body(request: Request, cap: int, limit: float) -> bytes:
    """The whole body, at most `cap` bytes, arriving within `limit` seconds."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > cap:
        raise PayloadTooLarge("body", f"at most {cap} bytes", f"{declared} bytes (content-length)")
    chunks: list[bytes] = []
    size = 0

    async def collect() -> None:
        nonlocal size
        async for part in request.stream():
            size += len(part)
            if size > cap:
                raise PayloadTooLarge("body", f"at most {cap} bytes", f"more than {cap} bytes")
            chunks.append(part)

    try:
        # uvicorn has no body timeout of its own: without this a client that trickles its body
        # holds the request (and what it buffered) for as long as it keeps the socket open.
        await asyncio.wait_for(collect(), limit)
    except asyncio.TimeoutError:
        raise RequestTimeout(f"body: expected the whole body within {limit:g} s (--body-timeout), received "
                             f"{size} bytes of {declared or 'an unknown number of'} by then",
                             field="body", expected=f"the whole body within {limit:g} s",
                             received=f"{size} bytes in {limit:g} s") from None
    return b"".join(chunks)
