"""A stand-in for the GE-Act gateway, run as its own process by the tests.

POST /act answers like the real gateway (msgpack ActionChunk, or {"error": envelope} with a 4xx/5xx
status) with a plausible chunk: hold the robot's current joint positions. `--mode` makes it
misbehave in the ways the client must survive:
  ok           valid chunk (optionally with predicted frames when return_future is set)
  error        503 with a StageUnavailable envelope
  invalid      422 with a ValidationFailure envelope
  wrong-shape  a valid ActionChunk for a 16-dof robot (validate_for("aloha") must refuse it)
  malformed    a msgpack map that is not an ActionChunk at all
  slow         valid chunk after --delay seconds
Prints "PORT <n>" on stdout once listening (port 0 picks a free one).
"""

from __future__ import annotations

import argparse
import sys
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from geact_proto import (
    ActionChunk,
    Metadata,
    PredictedFrames,
    StageUnavailable,
    ValidationFailure,
    WireError,
    packb,
    unpackb,
)

MSGPACK = "application/msgpack"


def _png(frame: np.ndarray) -> bytes:
    import io

    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def make_handler(mode: str, delay: float):
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args) -> None:  # keep test output clean
            pass

        def _send(self, status: int, body: bytes, ctype: str = MSGPACK) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            if self.path == "/healthz":
                self._send(200, b'{"status": "ok"}', "application/json")
            elif self.path == "/metadata":
                self._send(200, packb(Metadata.default(model="standin").to_wire()))
            elif self.path.startswith("/futures/"):
                # Like the gateway: a chunk's predicted frames by its id, PNG bytes in msgpack.
                chunk_id = self.path.split("/")[2].split("?")[0]
                frame = _png(np.full((256, 384, 3), 7, np.uint8))
                frames = {v: [frame] * 6 for v in ("top", "left_wrist", "right_wrist")}
                self._send(200, PredictedFrames(chunk_id=chunk_id, frames=frames, timing_ms={"total": 1.0}).packb())
            else:
                self._send(404, WireError.from_exception(ValidationFailure("path", "/act", self.path)).packb())

        def do_POST(self) -> None:
            body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
            if self.path != "/act":
                self._send(404, WireError.from_exception(ValidationFailure("path", "/act", self.path)).packb())
                return
            doc = unpackb(body)
            if mode == "error":
                err = StageUnavailable("no live worker for stage(s) ['svp']", stage="svp")
                self._send(503, WireError.from_exception(err).packb())
                return
            if mode == "invalid":
                self._send(422, WireError.from_exception(ValidationFailure("state", "14 floats", "3 floats")).packb())
                return
            if mode == "malformed":
                self._send(200, packb({"actions": "not an array", "model": 3}))
                return
            if mode == "slow":
                time.sleep(delay)
            state = np.asarray(doc["state"], dtype=np.float32)
            if mode == "wrong-shape":
                state = np.zeros(16, np.float32)
            chunk = ActionChunk(actions=np.tile(state, (52, 1)), sparse_actions=np.tile(state, (2, 1)),
                                timing_ms={"total": 1.0}, model="standin", robot_id=doc.get("robot_id"))
            self._send(200, packb(chunk.to_wire()))

    return Handler


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--mode", default="ok")
    ap.add_argument("--delay", type=float, default=0.5)
    args = ap.parse_args()
    server = ThreadingHTTPServer(("127.0.0.1", args.port), make_handler(args.mode, args.delay))
    print(f"PORT {server.server_address[1]}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    sys.exit(0)


if __name__ == "__main__":
    main()
