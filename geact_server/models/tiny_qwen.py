"""Offline Qwen3.5 plumbing: a tiny random Qwen3.5 VLM for CPU tests and the `debug` preset, and a
processor loader that works without torchvision.

Nothing here downloads anything. The tiny model is the real transformers class
(`Qwen3_5ForConditionalGeneration`: hybrid Gated-DeltaNet + gated full attention text stack, the
Qwen3.5 vision tower with patch 16 and 2x2 merge), only narrow: about 0.5M parameters, built from
a seed. Its tokenizer is a byte-level BPE trained with `tokenizers` on a small built-in corpus of
robot instructions, with the special tokens the Qwen3-VL processor and chat format need. Both are
deterministic in the seed, so an in-memory build and a saved-and-reloaded directory agree exactly.
Its HF config (`tiny_qwen35_config`) and the special tokens live in vlm_configs.py beside the
paper-shaped config, so presets can size the layer gate without importing this module's stack.

Why a processor shim: transformers 5.27 cannot construct `Qwen3VLProcessor` when torchvision is
absent (its video processor needs torchvision, and even `video_processor=None` fails the class
check because `VideoProcessorMixin` is not exported). We never feed video, so
`ImageQwen3VLProcessor` is the same processor without the video slot. On disk we still write the
standard layout (`processor_class: Qwen3VLProcessor` with a video entry), so a machine that has
torchvision loads the directory with plain `AutoProcessor`; `load_qwen35_processor` tries that
first and falls back to the shim.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import (
    AutoImageProcessor,
    AutoProcessor,
    AutoTokenizer,
    Qwen3_5ForConditionalGeneration,
    Qwen3VLProcessor,
)
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
from transformers.models.qwen3_5.tokenization_qwen3_5 import PRETOKENIZE_REGEX, Qwen3_5Tokenizer

from .vlm_configs import (  # noqa: F401  (re-exported)
    IM_END,
    IM_START,
    IMAGE_PAD,
    PAD,
    SPECIAL_TOKENS,
    TINY_VOCAB,
    VIDEO_PAD,
    VISION_END,
    VISION_START,
    tiny_qwen35_config,
)

# A small built-in corpus: enough merges that common instruction words are single tokens.
_CORPUS = """\
pick up the red cup and place it in the bowl
put the green block on top of the blue block
open the top drawer and take out the towel
close the drawer, then push the box to the left
fold the towel in half and put it on the table
stack the cups from largest to smallest
pour the water from the bottle into the glass
move the apple next to the banana on the plate
hand the screwdriver to the person on the right
wipe the table with the sponge until it is clean
insert the plug into the socket on the wall
turn the knob clockwise by 90 degrees
grasp the handle with the left arm and lift the lid
press the button twice, wait 2 seconds, press it again
sort the objects by colour: red, green, blue, yellow
bring the bowl back to the starting position
slide the tray 10 cm forward, then release it
hang the shirt on the hanger in the closet
place the fork to the left of the plate and the knife to the right
rotate the bottle so that the label faces the camera
Do not touch the glass! Pick the mug instead.
What is on the table? Two cups, one plate and 3 spoons.
The robot arm moves slowly toward the white box near the window.
"""

# ----------------------------------------------------------------------------- tokenizer


def train_tiny_tokenizer(vocab_size: int = TINY_VOCAB) -> Qwen3_5Tokenizer:
    """A byte-level BPE (Qwen3.5 pre-tokenizer regex) trained on the built-in corpus; offline and
    deterministic. Special tokens take ids 0..6 and are registered as special, so user text that
    spells one of them is only treated as text when tokenized with `split_special_tokens=True`."""
    bpe = Tokenizer(models.BPE())
    bpe.normalizer = normalizers.NFC()
    bpe.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    bpe.train_from_iterator(_CORPUS.splitlines() * 4, trainer)
    state = json.loads(bpe.to_str())["model"]
    tok = Qwen3_5Tokenizer(
        vocab=state["vocab"], merges=[tuple(m) for m in state["merges"]],
        unk_token=PAD, eos_token=IM_END, pad_token=PAD,
        extra_special_tokens={"image_token": IMAGE_PAD, "video_token": VIDEO_PAD,
                              "vision_start_token": VISION_START, "vision_end_token": VISION_END})
    tok.add_tokens([IM_START, IM_END], special_tokens=True)  # already in the vocab: ids kept
    assert len(tok) <= vocab_size, (len(tok), vocab_size)
    return tok


# ----------------------------------------------------------------------------- processor


class ImageQwen3VLProcessor(Qwen3VLProcessor):
    """`Qwen3VLProcessor` without the video slot (usable without torchvision; see module doc)."""

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        super().__init__(image_processor, tokenizer, None, chat_template=chat_template, **kwargs)


def image_processor_for(patch_size: int = 16, merge_size: int = 2, temporal_patch_size: int = 2):
    """The Qwen3.5 image processor (PIL backend: no torchvision needed): [-1, 1] normalization."""
    return Qwen2VLImageProcessorPil(
        patch_size=patch_size, merge_size=merge_size, temporal_patch_size=temporal_patch_size,
        image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])


def load_qwen35_processor(path: str | os.PathLike):
    """AutoProcessor from a local Qwen3.5 directory, or, when that cannot be built here (no
    torchvision), the image-only shim from the directory's own tokenizer and image processor."""
    try:
        proc = AutoProcessor.from_pretrained(path, local_files_only=True)
        if hasattr(proc, "image_processor") and hasattr(proc, "tokenizer"):
            return proc
    except ImportError:  # "Qwen3VLVideoProcessor requires the Torchvision library"
        pass
    return ImageQwen3VLProcessor(
        image_processor=AutoImageProcessor.from_pretrained(path, local_files_only=True),
        tokenizer=AutoTokenizer.from_pretrained(path, local_files_only=True))


def save_qwen35_processor(proc, out_dir: str | os.PathLike) -> None:
    """Save in the standard Qwen3.5 layout (loadable by AutoProcessor where torchvision exists)."""
    proc.save_pretrained(out_dir)
    cfg_path = Path(out_dir) / "processor_config.json"
    cfg = json.loads(cfg_path.read_text())
    ip = proc.image_processor
    cfg["processor_class"] = "Qwen3VLProcessor"
    cfg.setdefault("video_processor", {
        "video_processor_type": "Qwen3VLVideoProcessor", "patch_size": ip.patch_size,
        "temporal_patch_size": ip.temporal_patch_size, "merge_size": ip.merge_size,
        "image_mean": list(ip.image_mean), "image_std": list(ip.image_std)})
    cfg_path.write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")


# ----------------------------------------------------------------------------- builders


def tiny_qwen35(seed: int = 0) -> tuple[Qwen3_5ForConditionalGeneration, ImageQwen3VLProcessor]:
    """Build the tiny random model and its processor in memory (no disk), deterministic in `seed`;
    the global torch RNG is left untouched."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen3_5ForConditionalGeneration(tiny_qwen35_config())
    model.eval()
    proc = ImageQwen3VLProcessor(image_processor=image_processor_for(), tokenizer=train_tiny_tokenizer())
    return model, proc


def build_tiny_qwen35(out_dir: str | os.PathLike, seed: int = 0) -> Path:
    """Write the tiny model + processor to `out_dir` with save_pretrained; reload it with
    `from_pretrained(out_dir, local_files_only=True)` (and `load_qwen35_processor`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model, proc = tiny_qwen35(seed)
    model.save_pretrained(out)
    save_qwen35_processor(proc, out)
    return out


def cached_tiny_qwen35_dir(seed: int = 0, root: str | os.PathLike | None = None) -> Path:
    """A built tiny directory under `root` (default: $GEACT_CACHE or the temp dir), keyed by
    seed. Safe for concurrent processes: each builds in a private folder and renames it into
    place; the loser of a race discards its copy."""
    base = Path(root or os.environ.get("GEACT_CACHE") or Path(tempfile.gettempdir()) / "geact-cache")
    final = base / f"tiny-qwen3_5-seed{seed}"
    if (final / "config.json").is_file():
        return final
    base.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=final.name + ".", dir=base))
    try:
        build_tiny_qwen35(staging, seed)
        try:
            os.rename(staging, final)
        except OSError:  # another process finished first: its copy is identical
            if not (final / "config.json").is_file():
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return final
