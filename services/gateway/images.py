"""Image fields of POST /act: base64 (JSON), JPEG/PNG bytes or uint8 arrays (msgpack); PNG out.

Any size up to MAX_IMAGE_SIDE per side is taken; the Observation letterboxes it to 256x384
(geact_proto/images.py, the policy training uses too). The declared size is checked from the
header BEFORE decoding, so a decompression bomb or an oversized upload costs nothing and the
error names the view and both sizes.
"""

from __future__ import annotations

import base64
import binascii
import io
from typing import Any

import numpy as np

from geact_proto import IMAGE_SIZE, MAX_IMAGE_SIDE, ValidationFailure
from geact_proto.schemas._arrays import describe

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
EXPECTED = (f"a base64 JPEG or PNG (JSON), JPEG/PNG bytes or a uint8 [H, W, 3] array (msgpack), "
            f"H and W at most {MAX_IMAGE_SIDE}")


def _b64(text: str, field: str) -> bytes:
    if text.startswith("data:") and "," in text:  # data URLs, as browsers produce them
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise ValidationFailure(field, "a base64-encoded JPEG or PNG", f"a string of {len(text)} characters "
                                "that is not valid base64") from None


def decode_image(value: Any, field: str) -> Any:
    """-> uint8 [H, W, 3] for encoded images; arrays pass through (Observation checks them)."""
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, str):
        raw = _b64(value, field)
    elif isinstance(value, (bytes, bytearray, memoryview)):
        raw = bytes(value)
    else:
        raise ValidationFailure(field, EXPECTED, f"{type(value).__name__} {describe(value)}")
    if not (raw.startswith(PNG_MAGIC) or raw.startswith(JPEG_MAGIC)):
        raise ValidationFailure(field, "JPEG or PNG data", f"{len(raw)} bytes that are neither JPEG nor PNG")
    from PIL import Image

    try:
        img = Image.open(io.BytesIO(raw))
        w, h = img.size
        if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
            raise ValidationFailure(field, f"an image of at most {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE} (HxW; "
                                    f"letterboxed to {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]})", f"a {img.format} of {h}x{w}")
        arr = np.asarray(img.convert("RGB"), dtype=np.uint8)  # convert() forces the full decode
    except ValidationFailure:
        raise
    except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError... for corrupt data
        raise ValidationFailure(field, "a decodable JPEG or PNG",
                                f"{len(raw)} bytes that do not decode ({type(exc).__name__})") from None
    return arr


def encode_png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    # compress_level 1: predicted frames are for a person to look at; speed beats size here.
    Image.fromarray(np.ascontiguousarray(frame)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def png_base64(frame: np.ndarray) -> str:
    return base64.b64encode(encode_png(frame)).decode("ascii")
