"""Hypothesis strategies for hostile input, shared by the codec, schema, HTTP and Zenoh tests.

The generated tests start from a VALID document and break it (`mutated`): a replaced, dropped
or added field anywhere in the tree, with values a peer could really send (NaN/Inf, huge ints,
wrong dtypes and shapes, zero-sized and huge arrays, unicode at the length limit, deep nesting,
timestamps and foreign msgpack ext types). Pure noise would only ever test the first check.

`HOSTILE` is the settings profile: a fixed seed (derandomize), >= 1,000 cases, no deadline
(2 shared cores), no example database (nothing written next to the repo). Each test also carries
a pytest-timeout cap of its own.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from geact_proto import ARRAY_EXT_CODE, MAX_INSTRUCTION_CHARS, ProtocolError, packb

CASES = 1000
HOSTILE = settings(max_examples=CASES, deadline=None, derandomize=True, database=None, print_blob=True,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                          HealthCheck.filter_too_much, HealthCheck.large_base_example])

WIRE_DTYPES = ("bool", "uint8", "int8", "int16", "int32", "int64", "uint16", "uint32", "float16", "float32",
               "float64", "bfloat16")


def assert_names_field(err: BaseException) -> None:
    """The contract every refusal keeps: a typed error whose envelope names the field, says what
    was expected and what came, and whose message leads with that field."""
    assert isinstance(err, ProtocolError), f"{type(err).__name__}: {err}"
    env = err.envelope
    assert env.field, env
    assert env.expected and env.received is not None, env
    assert env.field in env.message, env


def outcome(text: str) -> None:
    """Tally an outcome for `--hypothesis-show-statistics` (e.g. "error images"); a no-op when
    the same check runs outside a generated test."""
    from hypothesis import event
    from hypothesis.errors import InvalidArgument

    try:
        event(text)
    except InvalidArgument:
        pass


def field_head(field: str) -> str:
    """"images.top" -> "images", "state[3]" -> "state": the part worth tallying."""
    return field.split(".")[0].split("[")[0]


# --------------------------------------------------------------------------- values

SPECIAL_FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 3.4e38, 1e39])
SPECIAL_INTS = st.sampled_from([0, -1, 1, 2**31, 2**63 - 1, -(2**63), 2**64 - 1, 255, 256, -129])
# Text a robot could send: any code point but surrogates (msgpack cannot carry them; the JSON
# tests add them), at and around the instruction limit, combining marks and astral emoji.
TEXT = st.one_of(
    st.text(max_size=40),
    st.sampled_from(["", " ", "\x00", "\u200b", "aloha", "top", "default"]),
    st.builds(lambda c, n: c * n, st.sampled_from(["a", "\u0301", "\U0001F600", "\u4e2d", "é"]),
              st.sampled_from([MAX_INSTRUCTION_CHARS - 1, MAX_INSTRUCTION_CHARS, MAX_INSTRUCTION_CHARS + 1, 64, 65])),
)


@st.composite
def arrays(draw, *, max_elems: int = 64) -> np.ndarray:
    """An array of any wire dtype and a small, possibly zero-sized, shape."""
    name = draw(st.sampled_from(WIRE_DTYPES))
    if name == "bfloat16":
        import ml_dtypes
        dtype = np.dtype(ml_dtypes.bfloat16)
    else:
        dtype = np.dtype(name)
    ndim = draw(st.integers(0, 5))
    shape = tuple(draw(st.lists(st.integers(0, 4), min_size=ndim, max_size=ndim)))
    size = math.prod(shape)
    if size > max_elems:
        shape, size = (max_elems,), max_elems
    raw = draw(st.binary(min_size=size * dtype.itemsize, max_size=size * dtype.itemsize))
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def image_like() -> st.SearchStrategy[np.ndarray]:
    """Arrays near the image contract: right shape wrong dtype, zero-sized, one pixel off, huge."""
    shapes = st.sampled_from([(256, 384, 3), (256, 384), (384, 256, 3), (0, 384, 3), (0, 0, 0), (256, 384, 4),
                              (1, 1, 3), (256, 384, 3, 1), (255, 384, 3), (512, 768, 3)])
    dtypes = st.sampled_from(["uint8", "float32", "int8", "bool", "uint16"])
    return st.builds(lambda s, d: np.zeros(s, d), shapes, dtypes)


SCALARS = st.one_of(st.none(), st.booleans(), SPECIAL_INTS, st.integers(-(2**63), 2**64 - 1), SPECIAL_FLOATS,
                    st.floats(allow_nan=True, allow_infinity=True), TEXT, st.binary(max_size=64))


@functools.lru_cache(maxsize=None)
def values(max_leaves: int = 8, *, with_arrays: bool = True) -> st.SearchStrategy[Any]:
    """Any document value: scalars, arrays, lists and string-keyed maps of them. Cached: hypothesis
    validates a strategy on first use, which for a recursive one costs more than drawing from it."""
    leaves = st.one_of(SCALARS, arrays(), image_like()) if with_arrays else SCALARS
    return st.recursive(leaves, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                       st.dictionaries(TEXT, kids, max_size=4)),
                        max_leaves=max_leaves)


# --------------------------------------------------------------------------- mutations

def _copy_tree(doc: Any) -> Any:
    """New dicts and lists, the same leaves: edits replace leaves, never write into them, and
    copying three 256x384 images per case would cost more than the case."""
    if isinstance(doc, dict):
        return {k: _copy_tree(v) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_copy_tree(v) for v in doc]
    return doc


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, prefix + (i,))
    return out


def _parent(doc: Any, path: tuple) -> Any:
    for part in path[:-1]:
        doc = doc[part]
    return doc


@st.composite
def mutated(draw, valid: dict, *, pool: st.SearchStrategy[Any] | None = None, max_edits: int = 3) -> Any:
    """`valid` (a JSON/msgpack-ready dict, not modified) with 0..max_edits edits at random paths:
    replace a value (drawn from `pool`, default `values()`), drop a key, add an unknown key, or
    nest the value absurdly deep."""
    doc = _copy_tree(valid)
    pool = values() if pool is None else pool
    for _ in range(draw(st.integers(0, max_edits))):
        paths = _paths(doc)
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "replace", "replace", "drop", "add", "nest"]))
        if not path:  # the root itself
            if op == "replace":
                return draw(pool)
            if op == "nest":
                return nested(doc, draw(st.integers(1, 80)))
            path = ()
        if op in ("add",) or not path:
            target = doc if not path else _parent(doc, path)[path[-1]]
            if isinstance(target, dict):
                target[draw(TEXT)] = draw(pool)
            continue
        parent = _parent(doc, path)
        if op == "drop" and isinstance(parent, dict):
            del parent[path[-1]]
        elif op == "drop" and isinstance(parent, list):
            parent.pop(path[-1])
        elif op == "nest":
            parent[path[-1]] = nested(parent[path[-1]], draw(st.integers(1, 80)))
        else:
            parent[path[-1]] = draw(pool)
    return doc


def nested(value: Any, depth: int) -> Any:
    for _ in range(depth):
        value = [value]
    return value


# --------------------------------------------------------------------------- msgpack bytes

def _array_ext(header: Any, data: bytes) -> bytes:
    h = msgpack.packb(header)
    return msgpack.packb(msgpack.ExtType(ARRAY_EXT_CODE, bytes((len(h) % 256,)) + h + data))


BAD_DIMS = st.lists(st.one_of(st.integers(-3, 10), st.sampled_from([2**62, 2**63, 10**19, True, 1.5]),
                              st.text(max_size=2)), max_size=10)
BAD_ARRAY_EXTS = st.one_of(
    # a header that lies: unknown dtype, negative/bool/float/huge dims, too many dims, wrong byte count
    st.builds(_array_ext, st.tuples(st.sampled_from(["uint8", "float32", "object", "complex64", "<f4", "", "bfloat16"]),
                                    BAD_DIMS).map(list), st.binary(max_size=64)),
    st.builds(_array_ext, values(4, with_arrays=False), st.binary(max_size=16)),
    # ext codes other than the array's, and the timestamp ext (-1) msgpack decodes itself
    st.builds(lambda c, d: msgpack.packb(msgpack.ExtType(c, d)), st.integers(0, 127), st.binary(max_size=32)),
    st.sampled_from([b"\xd6\xff\x00\x00\x00\x00", b"\xd7\xff" + b"\x00" * 8, b"\xd5\xff\x00\x00", b"\xc7\x00\x01"]),
)


@st.composite
def hostile_msgpack(draw, valid: dict) -> bytes:
    """Bytes a peer could put on the wire instead of `valid`'s encoding."""
    kind = draw(st.sampled_from(["mutated", "mutated", "mutated", "truncated", "flipped", "ext", "deep", "noise",
                                 "not-a-map", "bytes-key"]))
    if kind == "mutated":
        try:
            return packb(draw(mutated(valid)))
        except ProtocolError:  # the encoder refused it (too deep): send what a foreign encoder would
            return b"\x91" * 40 + b"\xc0"
    good = packb(valid)
    if kind == "truncated":
        return good[: draw(st.integers(0, len(good) - 1))]
    if kind == "flipped":
        i = draw(st.integers(0, len(good) - 1))
        return good[:i] + bytes((good[i] ^ draw(st.integers(1, 255)),)) + good[i + 1:]
    if kind == "ext":  # a valid map whose one field is a bad ext
        key = draw(st.sampled_from(sorted(valid)))
        body = {k: v for k, v in valid.items() if k != key}
        head = packb(body)
        # rebuild the map header with one more entry, then append key + the bad ext
        n = len(body) + 1
        assert n < 16
        return bytes((0x80 | n,)) + head[1:] + msgpack.packb(key) + draw(BAD_ARRAY_EXTS)
    if kind == "deep":
        return b"\x91" * draw(st.integers(1, 3000)) + b"\xc0"
    if kind == "bytes-key":  # msgpack maps may have bin keys (strict_map_key allows str and bytes)
        doc = {k: v for k, v in valid.items()}
        key = draw(st.sampled_from(sorted(doc)))
        value = doc.pop(key)
        head = packb(doc) if doc else b"\x80"
        bin_key = msgpack.packb(key.encode(), use_bin_type=True)
        return bytes((0x80 | (len(doc) + 1),)) + head[1:] + bin_key + packb(value)
    if kind == "not-a-map":
        return msgpack.packb(draw(SCALARS), use_bin_type=True)
    return draw(st.binary(max_size=200))
