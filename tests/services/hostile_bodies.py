"""What a hostile or broken robot sends: image payloads for one view (headers that lie about the
size, huge or zero, truncated and foreign formats, base64 that is not, data URLs; built once per
process, encoding is the slow part) and whole msgpack /act bodies (`msgpack_bodies`), shared by
the HTTP and the Zenoh-observation tests."""

from __future__ import annotations

import base64
import functools
import struct
import zlib

import numpy as np
from hypothesis import strategies as st

from geact_proto import packb

from tests.services.helpers import VIEWS, encoded
from tests.strategies import hostile_msgpack, image_like, mutated, values


def png_header(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares width x height (valid CRCs) and that has no pixel data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


@functools.lru_cache(maxsize=1)
def valid_png() -> bytes:
    return encoded(np.zeros((256, 384, 3), np.uint8), "PNG")


@functools.lru_cache(maxsize=1)
def hostile_images() -> tuple[bytes, ...]:
    png, jpeg = valid_png(), encoded(np.zeros((256, 384, 3), np.uint8), "JPEG")
    return (
        png_header(384, 256),  # the right size, no pixels
        png_header(100_000, 100_000),  # a decompression bomb's header
        png_header(2**31 - 1, 1),
        png_header(0, 0),
        png_header(384, 0),
        encoded(np.zeros((1, 1, 3), np.uint8), "PNG"),
        encoded(np.zeros((256, 384), np.uint8), "PNG"),  # grayscale, right size: converted to RGB
        encoded(np.zeros((256, 384, 4), np.uint8), "PNG"),  # RGBA, right size
        encoded(np.zeros((384, 256, 3), np.uint8), "PNG"),  # transposed
        png[:40], png[:-12], jpeg[:200], jpeg[:3],
        b"GIF89a" + b"\x00" * 20, b"", b"\x00" * 64,
        b"\x89PNG\r\n\x1a\n" + b"\xff" * 32,
    )


def as_json(raw: bytes) -> str:
    return base64.b64encode(raw).decode("ascii")


JSON_ONLY = ("not base64!", "data:image/png;base64,", "data:image/png;base64,!!!!", "====", "aGk", "\ud800",
             "data:,")


VALID_MSGPACK = {"embodiment": "aloha", "instruction": "pick up the red cube", "robot_id": "r1",
                 "images": {v: np.zeros((256, 384, 3), np.uint8) for v in VIEWS}, "state": np.zeros(14, np.float32)}


@st.composite
def msgpack_bodies(draw) -> bytes:
    """A valid msgpack /act body with fields broken (half the cases), or broken bytes."""
    if draw(st.booleans()):
        pool = st.one_of(values(), image_like(), st.sampled_from(hostile_images()))
        try:
            return packb(draw(mutated(VALID_MSGPACK, pool=pool)))
        except Exception:  # refused by our own encoder (too deep): a foreign one would send it
            return b"\x91" * 64 + b"\xc0"
    return draw(hostile_msgpack(VALID_MSGPACK))
