"""Generated hostile input for the msgpack tensor codec: every payload either decodes or raises a
CodecError naming the field path; nothing else (no RecursionError, ValueError, OverflowError).

Found here and fixed in geact_proto.codec: nesting deeper than Python's recursion limit (msgpack
allows 1024 levels) crashed the tree walk with RecursionError; a zero-sized array with a dim
numpy cannot index, e.g. (0, 10**19), passed the byte count and crashed reshape with ValueError.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from geact_proto import CodecError, PayloadTooLarge, packb, unpackb
from geact_proto.codec import MAX_DEPTH, check_depth, decode_array
from geact_proto.schemas._base import _equal

from tests.fixtures.strategies import HOSTILE, arrays, assert_names_field, hostile_msgpack, nested, values

DOC = {"name": "x", "state": np.arange(4, dtype=np.float32), "images": {"top": np.zeros((2, 3, 3), np.uint8)},
       "seed": 3, "tags": ["a", 1.5, None], "flag": True}


def _decode(data: bytes, **kw):
    try:
        return unpackb(data, **kw)
    except CodecError as e:
        assert_names_field(e)
        return e


@pytest.mark.timeout(120)
@HOSTILE
@given(hostile_msgpack(DOC))
def test_hostile_bytes_decode_or_name_the_field(data):
    _decode(data)


@pytest.mark.timeout(120)
@HOSTILE
@given(values(12))
def test_any_value_round_trips_or_is_refused_by_name(value):
    try:
        data = packb({"v": value})
    except CodecError as e:  # e.g. nested deeper than MAX_DEPTH
        assert_names_field(e)
        return
    out = unpackb(data)
    assert _equal(_normal(out["v"]), _normal(value))


def _normal(v):
    """What the wire keeps: tuples become lists, NaN stays NaN (compared bitwise by _equal)."""
    if isinstance(v, (list, tuple)):
        return [_normal(x) for x in v]
    if isinstance(v, dict):
        return {k: _normal(x) for k, x in v.items()}
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


@pytest.mark.timeout(120)
@HOSTILE
@given(arrays(), st.integers(0, 40))
def test_truncated_or_padded_array_bytes_are_refused_by_name(arr, cut):
    data = packb({"a": arr})
    ext = msgpack.unpackb(data)["a"]
    if cut:
        broken = msgpack.ExtType(ext.code, ext.data[:-cut] if cut <= len(ext.data) else b"")
    else:
        broken = msgpack.ExtType(ext.code, ext.data + b"\x00")
    with pytest.raises(CodecError) as ei:
        decode_array(broken, field="a")
    assert_names_field(ei.value)


@pytest.mark.parametrize("depth", [MAX_DEPTH - 1, MAX_DEPTH, MAX_DEPTH + 1, 999, 1000, 1023, 1024, 5000])
def test_deep_nesting_is_a_codec_error_not_a_crash(depth):
    data = b"\x91" * depth + b"\xc0"
    out = _decode(data)
    assert isinstance(out, CodecError) == (depth > MAX_DEPTH)
    maps = b"\x81\xa1k" * depth + b"\xc0"
    assert isinstance(_decode(maps), CodecError) == (depth > MAX_DEPTH)
    doc = {"state": nested(0.0, depth - 1)}  # `depth` levels, as a JSON body would nest them
    if depth > MAX_DEPTH:
        with pytest.raises(CodecError) as ei:
            check_depth(doc, field="body")
        assert ei.value.field.startswith("state[0]")
        with pytest.raises(CodecError):
            packb(doc)
    else:
        check_depth(doc)
        assert _equal(unpackb(packb(doc)), doc)


@pytest.mark.parametrize("shape", [[0, 10**19], [0, 2**62, 2**62], [2**63], [0] * 8 + [1]])
def test_impossible_shapes_are_refused_by_name(shape):
    header = msgpack.packb(["uint8", shape])
    ext = msgpack.ExtType(1, bytes((len(header),)) + header)
    err = _decode(msgpack.packb({"images": {"top": ext}}))
    assert isinstance(err, CodecError) and err.field == "images.top", err


def test_oversized_and_empty_payloads():
    big = packb({"a": np.zeros(1000, np.uint8)})
    with pytest.raises(PayloadTooLarge) as ei:
        unpackb(big, max_bytes=999, field="body")
    assert_names_field(ei.value)
    assert ei.value.field == "body" and str(len(big)) in ei.value.envelope.received
    for data in (b"", b"\xc1", b"\x92\x01"):
        assert isinstance(_decode(data), CodecError)


def test_foreign_ext_types_name_their_path():
    # msgpack's own timestamp ext (-1) decodes to a Timestamp: not an array, left to the schema.
    ts = unpackb(b"\x81\xa1t\xd6\xff\x00\x00\x00\x00")
    assert isinstance(ts["t"], msgpack.Timestamp)
    err = _decode(msgpack.packb({"images": {"left_wrist": msgpack.ExtType(42, b"\x00")}}))
    assert err.field == "images.left_wrist" and "ext type 42" in err.envelope.received
