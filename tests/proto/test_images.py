"""The one image policy (geact_proto/images.py): letterbox to 256x384, aspect ratio kept, zero padding,
and the identity on a frame that is already 256x384 (the sim and the shipped checkpoint).
tests/server/test_image_policy.py checks that training and serving both go through it."""

from __future__ import annotations

import numpy as np
import pytest

from geact_proto import IMAGE_SIZE, letterbox
from geact_proto.images import letterbox_box


def frames(shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    # 1..255, never 0: the padding is then exactly the zero pixels of the result
    return np.random.default_rng(seed).integers(1, 256, shape, dtype=np.uint8)


def test_a_model_sized_frame_is_returned_as_is():
    one = frames((*IMAGE_SIZE, 3))
    assert letterbox(one) is one
    batch = frames((5, 2, *IMAGE_SIZE, 3))
    assert letterbox(batch) is batch


@pytest.mark.parametrize("shape, box", [
    ((480, 640), (0, 21, 256, 341)),   # 4:3, the usual webcam: bars left and right
    ((240, 320), (0, 21, 256, 341)),
    ((512, 512), (0, 64, 256, 256)),
    ((200, 600), (64, 0, 128, 384)),   # wider than 3:2: bars above and below
    ((128, 192), (0, 0, 256, 384)),    # 3:2 scales to fill, no bars
])
def test_aspect_ratio_kept_and_the_rest_zero(shape, box):
    top, left, rh, rw = letterbox_box(*shape)
    assert (top, left, rh, rw) == box
    assert abs(rw / rh - shape[1] / shape[0]) < 2 / min(rh, rw)  # aspect kept to the pixel
    out = letterbox(frames((*shape, 3)))
    assert out.shape == (*IMAGE_SIZE, 3) and out.dtype == np.uint8
    content = np.zeros(IMAGE_SIZE, bool)
    content[top:top + rh, left:left + rw] = True
    assert (out[content] > 0).all() and not out[~content].any()


def test_a_batch_is_each_frame_letterboxed():
    batch = frames((2, 3, 60, 80, 3))
    out = letterbox(batch)
    assert out.shape == (2, 3, *IMAGE_SIZE, 3)
    for i in range(2):
        for j in range(3):
            assert np.array_equal(out[i, j], letterbox(batch[i, j]))


@pytest.mark.parametrize("bad", [np.zeros((10, 10, 3), np.float32), np.zeros((10, 10), np.uint8),
                                 np.zeros((10, 10, 4), np.uint8), np.zeros((0, 10, 3), np.uint8)])
def test_not_a_frame_is_refused(bad):
    with pytest.raises(ValueError, match="letterbox: expected uint8"):
        letterbox(bad)
