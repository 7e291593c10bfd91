"""Tensor codec on msgpack: numpy arrays travel as (dtype name, shape, raw little-endian bytes).

Why this format (docs/design.md section 3, "Wire"):
  * never pickle: a pickled payload is remote code execution (LeRobot's gRPC mistake);
  * dtype goes BY NAME because bfloat16 has no numpy dtype string (it is '<V2'); the receiver
    rebuilds it with ml_dtypes (or torch) from the name;
  * raw bytes, not base64 or nested lists: a 1 MB latent encodes in ~0.16 ms, decodes in ~0.04 ms.

An array becomes a msgpack ExtType with code ARRAY_EXT_CODE whose data is

    [u8 header_len][msgpack header: [dtype_name, [dim0, dim1, ...]]][raw C-order bytes]

The length prefix lets any msgpack implementation find the raw bytes without a streaming parser.
Decoding happens after msgpack has parsed the whole document, walking the tree, so that every
error names the field path ("images.top", "latents") the bad tensor sits at.

Decoded arrays are zero-copy views (np.frombuffer) over the ExtType's bytes, hence READ-ONLY.
Pass copy=True to unpackb/decode_array when the receiver must write into them.
"""

from __future__ import annotations

import math
import sys
from typing import Any, Final

import msgpack
import numpy as np

from geact_proto.errors import CodecError, PayloadTooLarge

ARRAY_EXT_CODE: Final[int] = 1
DEFAULT_MAX_BYTES: Final[int] = 256 * 1024 * 1024
MAX_NDIM: Final[int] = 8
# Levels of nested maps and lists a document may have. Every geact message has at most 4; msgpack allows
# 1024, which is past Python's recursion limit for the tree walks below (a crash, not an error).
MAX_DEPTH: Final[int] = 32

# The closed set of dtypes a peer may send. Anything else (object, str, structured, complex,
# datetime) is refused: object arrays could not be rebuilt without pickle anyway.
DTYPE_NAMES: Final[tuple[str, ...]] = (
    "bool", "uint8", "int8", "int16", "int32", "int64", "uint16", "uint32",
    "float16", "float32", "float64", "bfloat16",
)
FLOAT_DTYPE_NAMES: Final[frozenset[str]] = frozenset({"float16", "float32", "float64", "bfloat16"})

_HEADER_MAX: Final[int] = 255  # fits the u8 length prefix; a real header is < 100 bytes
_LITTLE_HOST: Final[bool] = sys.byteorder == "little"


def bfloat16_dtype() -> np.dtype:
    """numpy dtype of bfloat16 via ml_dtypes; ml_dtypes is optional so the import is lazy."""
    try:
        import ml_dtypes
    except ImportError as exc:
        raise CodecError("bfloat16", "ml_dtypes installed to decode bfloat16 tensors",
                         "ml_dtypes is not importable; pip install 'geact-proto[bf16]'") from exc
    return np.dtype(ml_dtypes.bfloat16)


def _dtype_for(name: str, field: str) -> np.dtype:
    if name not in DTYPE_NAMES:
        raise CodecError(field, f"dtype one of {list(DTYPE_NAMES)}", f"dtype {name!r}")
    if name == "bfloat16":
        try:
            return bfloat16_dtype()
        except CodecError as exc:
            raise CodecError(field, exc.envelope.expected or "", exc.envelope.received) from None
    return np.dtype(name).newbyteorder("<")


def dtype_name(dtype: np.dtype) -> str:
    """The wire name of a dtype, byte order stripped ('>f4' and '<f4' are both 'float32')."""
    return np.dtype(dtype).name


def is_float_dtype(dtype: np.dtype) -> bool:
    """True for the float dtypes the wire carries, bfloat16 included (its numpy kind is 'V')."""
    return dtype_name(dtype) in FLOAT_DTYPE_NAMES


def _path(root: str, path: str) -> str:
    return path or root


# --------------------------------------------------------------------------- single arrays

def encode_array(arr: np.ndarray, *, field: str = "array") -> msgpack.ExtType:
    """One array -> ExtType; raises CodecError naming `field` for dtypes the wire refuses."""
    name = dtype_name(arr.dtype)
    if name not in DTYPE_NAMES:
        raise CodecError(field, f"dtype one of {list(DTYPE_NAMES)}", f"dtype {arr.dtype.str!r} ({name})")
    if arr.ndim > MAX_NDIM:
        raise CodecError(field, f"at most {MAX_NDIM} dims", f"{arr.ndim} dims")
    if not arr.flags.c_contiguous:
        arr = arr.copy(order="C")  # not np.ascontiguousarray: it turns 0-d arrays into 1-d
    order = arr.dtype.byteorder
    if arr.dtype.itemsize > 1 and (order == ">" or (order == "=" and not _LITTLE_HOST)):
        # Byte-swap as plain unsigned ints so this also works for bfloat16.
        raw = arr.reshape(-1).view(f"u{arr.dtype.itemsize}").byteswap()
    else:
        raw = arr.reshape(-1).view(np.uint8)
    header = msgpack.packb([name, list(arr.shape)])
    # join copies the raw buffer once; ExtType insists on a bytes object.
    return msgpack.ExtType(ARRAY_EXT_CODE, b"".join((bytes((len(header),)), header, memoryview(raw).cast("B"))))


def decode_array(ext: msgpack.ExtType | bytes, *, field: str = "array", copy: bool = False) -> np.ndarray:
    """ExtType (or its data bytes) -> array; zero-copy and read-only unless copy=True."""
    if isinstance(ext, msgpack.ExtType):
        if ext.code != ARRAY_EXT_CODE:
            raise CodecError(field, f"msgpack ext type {ARRAY_EXT_CODE} (array)", f"ext type {ext.code}")
        data = ext.data
    else:
        data = ext
    if not isinstance(data, (bytes, bytearray)) or len(data) < 1:
        got = len(data) if isinstance(data, (bytes, bytearray)) else type(data).__name__
        raise CodecError(field, "an encoded array", f"{got} bytes")
    hlen = data[0]
    if len(data) < 1 + hlen:
        raise CodecError(field, f"an array header of {hlen} bytes", f"{len(data) - 1} bytes")
    try:
        header = msgpack.unpackb(data[1:1 + hlen])
    except Exception:
        raise CodecError(field, "an array header [dtype, shape]", "undecodable header bytes") from None
    if not (isinstance(header, list) and len(header) == 2 and isinstance(header[0], str)
            and isinstance(header[1], list)):
        raise CodecError(field, "an array header [dtype, shape]", repr(header))
    name, shape = header
    dtype = _dtype_for(name, field)
    if len(shape) > MAX_NDIM:
        raise CodecError(field, f"at most {MAX_NDIM} dims", f"{len(shape)} dims")
    for dim in shape:
        if type(dim) is not int or dim < 0:
            raise CodecError(field, "non-negative integer dims", f"shape {shape}")
    count = math.prod(shape)
    nbytes = len(data) - 1 - hlen
    if count * dtype.itemsize != nbytes:
        raise CodecError(field, f"{count * dtype.itemsize} bytes for {name} {tuple(shape)}",
                         f"{nbytes} bytes")
    arr = np.frombuffer(data, dtype=dtype, count=count, offset=1 + hlen)
    if dtype.itemsize > 1 and name == "bfloat16" and not _LITTLE_HOST:  # pragma: no cover
        arr = arr.view("<u2").astype("=u2").view(dtype)
    try:
        arr = arr.reshape(tuple(shape))
    except (ValueError, OverflowError):
        # Only a zero-sized array gets here with dims numpy cannot index, e.g. (0, 10**19):
        # the byte count matched (0 == 0) but the shape is still not an array.
        raise CodecError(field, "dims numpy can hold (each below 2**63, the size below 2**63 bytes)",
                         f"shape {shape}") from None
    return arr.copy() if copy else arr


# --------------------------------------------------------------------------- documents

def _too_deep(root: str, path: str, limit: int = MAX_DEPTH) -> CodecError:
    return CodecError(_path(root, path), f"at most {limit} levels of nested maps and lists",
                      f"more than {limit} levels")


def check_depth(obj: Any, *, field: str = "payload", limit: int = MAX_DEPTH) -> Any:
    """Raise CodecError naming the path where maps and lists nest more than `limit` levels (the rule
    `unpackb` applies), iteratively so absurd nesting costs no recursion. For documents that did not
    come through `unpackb`: JSON bodies."""
    stack: list[tuple[Any, str, int]] = [(obj, "", 0)]
    while stack:
        node, path, depth = stack.pop()
        if not isinstance(node, (dict, list)):
            continue
        if depth >= limit:
            raise _too_deep(field, path, limit)
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for key, value in items:
            if isinstance(value, (dict, list)):
                if isinstance(node, dict):
                    sub = f"{path}.{key}" if path else str(key)
                else:
                    sub = f"{_path(field, path)}[{key}]"
                stack.append((value, sub, depth + 1))
    return obj


def _encode_tree(obj: Any, root: str, path: str, depth: int = 0) -> Any:
    if depth >= MAX_DEPTH and isinstance(obj, (dict, list, tuple)):
        raise _too_deep(root, path)
    if isinstance(obj, np.ndarray):
        return encode_array(obj, field=_path(root, path))
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            if not isinstance(key, str):
                raise CodecError(_path(root, path), "string map keys", f"key {key!r}")
            out[key] = _encode_tree(value, root, f"{path}.{key}" if path else key, depth + 1)
        return out
    if isinstance(obj, (list, tuple)):
        return [_encode_tree(v, root, f"{_path(root, path)}[{i}]", depth + 1) for i, v in enumerate(obj)]
    if isinstance(obj, (np.bool_, np.integer, np.floating)) or (
            isinstance(obj, np.generic) and dtype_name(obj.dtype) == "bfloat16"):
        return obj.item()  # a numpy scalar is just a number on the wire
    if obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        return obj
    raise CodecError(_path(root, path), "a dict, list, str, bytes, number, bool, None or ndarray",
                     type(obj).__name__)


def _decode_tree(obj: Any, root: str, path: str, copy: bool, depth: int = 0) -> Any:
    if depth >= MAX_DEPTH and isinstance(obj, (dict, list)):
        raise _too_deep(root, path)
    if isinstance(obj, msgpack.ExtType):
        return decode_array(obj, field=_path(root, path), copy=copy)
    if isinstance(obj, dict):  # fresh containers from msgpack: safe to fill in place
        for key, value in obj.items():
            if isinstance(value, (dict, list, msgpack.ExtType)):
                obj[key] = _decode_tree(value, root, f"{path}.{key}" if path else str(key), copy, depth + 1)
        return obj
    if isinstance(obj, list):
        for i, value in enumerate(obj):
            if isinstance(value, (dict, list, msgpack.ExtType)):
                obj[i] = _decode_tree(value, root, f"{_path(root, path)}[{i}]", copy, depth + 1)
        return obj
    return obj


def packb(obj: Any, *, field: str = "payload") -> bytes:
    """Nested dict/list of plain values and numpy arrays -> msgpack bytes."""
    return msgpack.packb(_encode_tree(obj, field, ""), use_bin_type=True)


def unpackb(data: bytes | bytearray | memoryview, *, max_bytes: int = DEFAULT_MAX_BYTES,
            field: str = "payload", copy: bool = False) -> Any:
    """msgpack bytes -> the document with arrays rebuilt; CodecError names the bad field path.

    `field` names the whole payload in errors that are not about one tensor (size, garbage).
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(field, "msgpack bytes", type(data).__name__)
    size = memoryview(data).nbytes
    if size > max_bytes:
        # Checked before parsing so an oversized body costs nothing to refuse.
        raise PayloadTooLarge(field, f"at most {max_bytes} bytes", f"{size} bytes")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad input
        raise CodecError(field, "a msgpack document", f"{size} bytes that are not msgpack "
                         f"({type(exc).__name__})") from None
    return _decode_tree(obj, field, "", copy)
