"""Numbers fixed by the paper (GE-Act 2.0, section 3 and appendix B) that every hop must agree on.

They live in the wire package, not in the model code, because a robot client validates against
them without installing the model stack.
"""

from __future__ import annotations

from typing import Final

# Bumped only on incompatible wire changes; also the root of every Zenoh key ("geact/v1").
PROTOCOL_VERSION: Final[str] = "geact.v1"

# (H, W) of every camera view: the CoAE downsamples 64x, so a 256x384 frame is a 4x6 = 24-token
# latent grid (docs/design.md section 2).
IMAGE_SIZE: Final[tuple[int, int]] = (256, 384)
# The largest camera frame side a robot may send (POST /act, Zenoh, openpi): any H x W up to it is
# letterboxed to IMAGE_SIZE (geact_proto/images.py). It bounds what one compressed JPEG/PNG may
# decode to (12 MB; its header is read first), which the body cap alone does not.
MAX_IMAGE_SIDE: Final[int] = 2048

# Schedule (N_d, N_s, H) = (4, 2, 52) (eq. 6): one dense action per control step up to frame 52,
# plus two sparse actions that partition the rest of the clip.
DENSE_ACTIONS: Final[int] = 52
SPARSE_ACTIONS: Final[int] = 2
# Dense keyframes every H / N_d = 52 / 4 = 13 actions (eq. 6): f0+13, f0+26, f0+39, f0+52.
KEYFRAME_STRIDE: Final[int] = 13
DENSE_KEYFRAMES: Final[int] = DENSE_ACTIONS // KEYFRAME_STRIDE  # N_d = 4
DENSE_KEYFRAME_OFFSETS: Final[tuple[int, ...]] = tuple(KEYFRAME_STRIDE * j for j in range(1, DENSE_KEYFRAMES + 1))
# Predicted visual frames per view: the 4 dense + 2 sparse keyframes.
PREDICTED_FRAMES: Final[int] = DENSE_KEYFRAMES + SPARSE_ACTIONS
# Where a planner without a clip end (the sim's scripted expert) takes the sparse actions: rows of a
# 0-based action trajectory KEYFRAME_STRIDE apart after the last dense row (51): (64, 77). A chunk
# then spans CHUNK_SPAN = 52 + 2 * 13 = 78 rows.
SPARSE_ACTION_ROWS: Final[tuple[int, ...]] = tuple(DENSE_ACTIONS - 1 + KEYFRAME_STRIDE * k
                                                   for k in range(1, SPARSE_ACTIONS + 1))
CHUNK_SPAN: Final[int] = DENSE_ACTIONS + KEYFRAME_STRIDE * SPARSE_ACTIONS

# The robot executes the first 30 dense actions, then asks again (receding horizon).
EXECUTE_N: Final[int] = 30
CONTROL_HZ: Final[int] = 30
DT: Final[float] = 1.0 / CONTROL_HZ

# Actions and proprio are zero-padded to 32 joint dims inside the model so one IDM serves every
# embodiment; the padding is masked out of the loss.
MAX_ACTION_DIM: Final[int] = 32

# Bounds what the gateway will hand to the VLM tokenizer; the paper's instruction window is
# 192 tokens, so 1000 characters is generous while still stopping abuse.
MAX_INSTRUCTION_CHARS: Final[int] = 1000
