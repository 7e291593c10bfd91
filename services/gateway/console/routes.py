"""The /console routes (see the package docstring). Everything heavy (JPEG encoding, building the
JSON snapshot) runs in the console's own single thread, never on the event loop or in the
executor the stage hops use."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import time
from pathlib import Path
from typing import Any, Callable, Optional

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, RedirectResponse, Response, StreamingResponse

from geact_proto import NotFound, Unauthenticated, ValidationFailure
from geact_proto.keys import check_robot_id

HERE = Path(__file__).resolve().parent
STATIC = {"console.js": "text/javascript; charset=utf-8", "console.css": "text/css; charset=utf-8",
          "favicon.svg": "image/svg+xml"}
COOKIE = "geact_console"
HEARTBEAT_S = 2.0  # the stream sends at least this often (workers, the sliding minute)
MIN_GAP_S = 0.2  # and at most 5 times a second, however many robots post
STREAM_S = 300.0  # then it ends and EventSource reconnects (no stream outlives a restart for long)
# The page runs no inline script or style and talks to nothing but this origin.
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
PAGE_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
                "Referrer-Policy": "no-referrer", "Cache-Control": "no-cache"}


DENIED = b"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>GE-Act console: not authorized</title><link rel="icon" href="/console/static/favicon.svg" type="image/svg+xml">
<link rel="stylesheet" href="/console/static/console.css"></head>
<body><main><h1>Not authorized</h1>
<p>This gateway requires its API token. Open <code>/console?token=&lt;GEACT_API_TOKEN&gt;</code> once;
the browser then keeps a cookie for the console.</p></main></body></html>
"""


def cookie_value(token: str) -> str:
    return hmac.new(token.encode(), b"geact-console-v1", hashlib.sha256).hexdigest()


def add_console_routes(app: FastAPI, *, token: Optional[str], gateway: Callable[[Request], Any]) -> None:
    files = {name: (HERE / name).read_bytes() for name in ("index.html", *STATIC)}  # read once, at build

    def check(request: Request) -> None:
        if token is None:
            return
        got = request.headers.get("authorization", "")
        if got.startswith("Bearer ") and hmac.compare_digest(got[7:].strip().encode(), token.encode()):
            return
        cookie = request.cookies.get(COOKIE, "")
        if cookie and hmac.compare_digest(cookie.encode(), cookie_value(token).encode()):
            return
        raise Unauthenticated("authorization: expected 'Bearer <GEACT_API_TOKEN>' (a browser: open "
                              "/console?token=<GEACT_API_TOKEN> once)", field="authorization",
                              expected="Bearer <token> or the console cookie",
                              received="a wrong token" if got or cookie else "nothing")

    def store(request: Request):
        console = gateway(request).console
        if console is None:
            raise NotFound("path: the console is off (geact gateway --console-robots 0)", field="path",
                           expected="a gateway with --console-robots > 0", received=request.url.path)
        return console

    async def in_console_thread(request: Request, fn: Callable, *args) -> Any:
        return await asyncio.get_running_loop().run_in_executor(gateway(request).console_pool, fn, *args)

    @app.get("/console", summary="Live console (HTML): views, imagined futures, actions, timings, workers",
             response_class=Response)
    async def console_page(request: Request) -> Response:
        query_token = request.query_params.get("token")
        if query_token is not None and token is not None:
            if not hmac.compare_digest(query_token.encode(), token.encode()):
                raise Unauthenticated("token: the console's ?token= is not GEACT_API_TOKEN", field="token",
                                      expected="GEACT_API_TOKEN", received="a wrong token")
            resp = RedirectResponse("/console", status_code=303, headers={"Cache-Control": "no-store"})
            resp.set_cookie(COOKIE, cookie_value(token), httponly=True, samesite="strict", path="/console")
            return resp
        try:
            check(request)
        except Unauthenticated:
            if "text/html" not in request.headers.get("accept", ""):
                raise  # an API client: the JSON envelope, as everywhere else
            return Response(DENIED, status_code=401, media_type="text/html; charset=utf-8",
                            headers={**PAGE_HEADERS, "WWW-Authenticate": "Bearer"})
        store(request)
        return Response(files["index.html"], media_type="text/html; charset=utf-8", headers=PAGE_HEADERS)

    @app.get("/console/static/{name}", include_in_schema=False)
    async def console_static(request: Request, name: str) -> Response:
        # Open on purpose: the page's code and style hold nothing secret, and the "not
        # authorized" page needs its stylesheet. Every route with data checks the token.
        if name not in STATIC:
            raise NotFound(f"name: no console file {name!r}", field="name", expected=f"one of {sorted(STATIC)}",
                           received=name)
        return Response(files[name], media_type=STATIC[name], headers=PAGE_HEADERS)

    def snapshot(request: Request) -> dict:
        gw = gateway(request)
        return gw.console.snapshot(workers=gw.replicas.status())

    @app.get("/console/state", summary="The console's data as JSON (what each event carries)")
    async def console_state(request: Request) -> Response:
        check(request)
        store(request)
        return JSONResponse(await in_console_thread(request, snapshot, request), headers={"Cache-Control": "no-store"})

    @app.get("/console/events", summary="Server-sent events: one `state` event per update (?once=1: one, then end)")
    async def console_events(request: Request) -> Response:
        check(request)
        console = store(request)
        once = request.query_params.get("once") in ("1", "true")

        async def stream():
            ev = console.subscribe()
            try:
                yield "retry: 1000\n\n"
                end = time.monotonic() + STREAM_S
                while not console.closed:
                    doc = await in_console_thread(request, lambda: json.dumps(snapshot(request), separators=(",", ":")))
                    yield f"event: state\ndata: {doc}\n\n"
                    if once or time.monotonic() > end:
                        return
                    try:
                        await asyncio.wait_for(ev.wait(), timeout=HEARTBEAT_S)
                    except asyncio.TimeoutError:
                        pass
                    ev.clear()
                    if not console.closed:
                        await asyncio.sleep(MIN_GAP_S)  # coalesce bursts (8 robots posting at once)
            finally:
                console.unsubscribe(ev)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    @app.get("/console/frames/{robot_id}/{seq}/{kind}/{view}/{index}.jpg", include_in_schema=False)
    async def console_frame(request: Request, robot_id: str, seq: int, kind: str, view: str, index: int) -> Response:
        check(request)
        console = store(request)
        check_robot_id(robot_id)
        if kind not in ("view", "future"):
            raise ValidationFailure("kind", "view or future", kind)
        data = await in_console_thread(request, console.image, robot_id, seq, kind, view, index)
        if data is None:  # replaced by a newer request meanwhile: the next event names the new one
            raise NotFound(f"seq: no frame {kind}/{view}/{index} of request {seq} of {robot_id!r} (replaced by a "
                           f"newer request?)", field="seq", expected="the seq of the robot's latest request",
                           received=seq)
        # A URL names one request's frame (an imagined one also names its chunk, ?chunk=, since they
        # follow the chunk), so the browser may keep it.
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=300, immutable"})
