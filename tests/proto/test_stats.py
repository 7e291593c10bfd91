"""geact_proto.percentiles: the one latency summary (keys p50, p90, ...) and the eq. 6 constants."""

import numpy as np
import pytest

import geact_proto
from geact_proto import (
    CHUNK_SPAN,
    DENSE_ACTIONS,
    DENSE_KEYFRAME_OFFSETS,
    KEYFRAME_STRIDE,
    PREDICTED_FRAMES,
    SPARSE_ACTION_ROWS,
    SPARSE_ACTIONS,
    percentiles,
)


def test_percentiles_keys_and_values():
    xs = [float(v) for v in range(1, 11)]
    assert percentiles(xs) == {"p50": 5.5, "p90": pytest.approx(9.1)}
    assert percentiles(np.asarray(xs), (50, 90, 99), digits=1, extra=("max", "mean")) == {
        "p50": 5.5, "p90": 9.1, "p99": 9.9, "max": 10.0, "mean": 5.5}
    assert percentiles([1.23456], (50,), digits=None) == {"p50": 1.23456}
    assert list(percentiles(xs, (50, 99.9))) == ["p50", "p99.9"]


def test_percentiles_empty_keeps_the_shape():
    assert percentiles([]) == {"p50": None, "p90": None}
    assert percentiles(iter(()), (50, 90, 99), extra=("max", "mean")) == dict.fromkeys(("p50", "p90", "p99", "max",
                                                                                        "mean"))


def test_percentiles_rejects_unknown_extra():
    with pytest.raises(ValueError, match="max"):
        percentiles([1.0], extra=("min",))


def test_eq6_schedule_constants():
    assert KEYFRAME_STRIDE == 13 and DENSE_KEYFRAME_OFFSETS == (13, 26, 39, 52)
    assert DENSE_KEYFRAME_OFFSETS[-1] == DENSE_ACTIONS
    assert PREDICTED_FRAMES == len(DENSE_KEYFRAME_OFFSETS) + SPARSE_ACTIONS == 6
    assert SPARSE_ACTION_ROWS == (64, 77) and CHUNK_SPAN == SPARSE_ACTION_ROWS[-1] + 1 == 78
    assert {"KEYFRAME_STRIDE", "percentiles"} <= set(geact_proto.__all__)
