"""VLM grounding (eq. 7): tiny Qwen3.5 offline round trip, text-span extraction, MiniLM, presets."""

from __future__ import annotations

import pytest
import torch

from geact_proto.errors import ValidationFailure

from geact_server.models import tiny_qwen
from geact_server.models.vlm import (
    PAPER_VLM_PARAMS,
    VLM_PRESETS,
    GroundingBackend,
    Qwen35Grounding,
    TextEncoderGrounding,
    VLMConfig,
    build_grounding,
    count_vlm_params,
    vlm_config_for_meta,
    vlm_preset,
)
from geact_server.registry import UnknownNameError
from geact_server.validation import ConfigError

SHORT = "pick up the red cup"
LONG = "open the top drawer and take out the towel, then fold it in half"


@pytest.fixture()
def offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants as hub_constants

    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True, raising=False)


def frames(b: int, seed: int, h: int = 256, w: int = 384) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, h, w, 3), dtype=torch.uint8, generator=g)


@pytest.fixture(scope="module")
def tiny() -> Qwen35Grounding:
    return build_grounding(VLM_PRESETS.get("debug"))


@pytest.fixture(scope="module")
def minilm() -> TextEncoderGrounding:
    return build_grounding(VLM_PRESETS.get("small"))


# ----------------------------------------------------------------------------- tiny Qwen3.5


def test_tiny_qwen_saves_and_reloads_offline(tmp_path, offline, tiny):
    from transformers import AutoModelForImageTextToText, Qwen3_5ForConditionalGeneration

    path = tiny_qwen.build_tiny_qwen35(tmp_path / "tiny", seed=0)
    model = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True)
    assert isinstance(model, Qwen3_5ForConditionalGeneration)
    assert 0.3e6 < sum(p.numel() for p in model.parameters()) < 0.8e6
    proc = tiny_qwen.load_qwen35_processor(path)
    assert proc.image_token_id == model.config.image_token_id
    assert proc.vision_start_token_id == model.config.vision_start_token_id

    reloaded = build_grounding(VLMConfig(backend="tiny_qwen3_5", path=str(path)))
    img = frames(1, 0)
    a, b = tiny(img, [SHORT]), reloaded(img, [SHORT])
    assert torch.equal(a.mask, b.mask)
    torch.testing.assert_close(a.states, b.states, rtol=0, atol=0)  # deterministic in the seed


def test_cached_dir_is_reused(tmp_path):
    first = tiny_qwen.cached_tiny_qwen35_dir(seed=3, root=tmp_path)
    assert tiny_qwen.cached_tiny_qwen35_dir(seed=3, root=tmp_path) == first
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no staging folder left behind


def test_output_has_all_states_and_fixed_window(tiny):
    hf = tiny.vlm.config.text_config
    out = tiny(frames(1, 0), [SHORT])
    assert tiny.num_states == hf.num_hidden_layers + 1
    assert out.states.shape == (1, hf.num_hidden_layers + 1, 192, hf.hidden_size)
    assert out.mask.shape == (1, 192) and out.mask.dtype == torch.bool
    n = tiny.count_tokens(SHORT)
    assert int(out.mask.sum()) == n and bool(out.mask[0, :n].all())
    assert not out.states[0, :, n:].any()  # left-aligned, zeros past the span
    assert not out.states.requires_grad


def test_span_is_the_instruction_only(tiny):
    inputs, starts, lengths = tiny.encode(frames(1, 0), [SHORT])
    ids = inputs["input_ids"][0]
    span = ids[starts[0]:starts[0] + lengths[0]].tolist()
    assert span == tiny.tokenizer(SHORT, add_special_tokens=False).input_ids
    cfg = tiny.vlm.config
    vision = {cfg.image_token_id, cfg.video_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id}
    assert not vision & set(span)
    assert int((ids == cfg.image_token_id).sum()) == tiny.num_vision_tokens == 96  # 256x384: 8 x 12
    # separate tokenization of prefix | instruction | suffix equals the processor's joint one
    joint = tiny.processor(images=[frames(1, 0)[0].numpy()], text=[tiny.PREFIX + SHORT + tiny.SUFFIX],
                           return_tensors="pt")
    assert torch.equal(joint["input_ids"], inputs["input_ids"])


def test_other_frame_sizes_still_give_96_vision_tokens(tiny):
    inputs, _, _ = tiny.encode(frames(1, 0, 480, 640), [SHORT])
    assert int((inputs["input_ids"] == tiny.vlm.config.image_token_id).sum()) == 96


def test_image_changes_states_not_span(tiny):
    a, b = tiny(frames(1, 0), [SHORT]), tiny(frames(1, 1), [SHORT])
    assert torch.equal(a.mask, b.mask)
    n = int(a.mask.sum())
    # h_0 is the token embedding: image-free. Deeper text-span states attended to the image.
    torch.testing.assert_close(a.states[:, 0, :n], b.states[:, 0, :n], rtol=0, atol=0)
    for layer in range(1, tiny.num_states):
        diff = (a.states[:, layer, :n] - b.states[:, layer, :n]).abs().max().item()
        assert diff > 1e-6, f"layer {layer}: text span ignores the image"


def test_batch_of_different_lengths_matches_single_runs(tiny):
    img = frames(2, 5)
    out = tiny(img, [SHORT, LONG])
    n_short, n_long = tiny.count_tokens(SHORT), tiny.count_tokens(LONG)
    assert out.mask.sum(1).tolist() == [n_short, n_long] and n_short != n_long
    for i, text in enumerate([SHORT, LONG]):
        single = tiny(img[i:i + 1], [text])
        torch.testing.assert_close(out.states[i:i + 1], single.states, rtol=1e-4, atol=1e-5)


def test_overlong_instruction_is_rejected(tiny):
    words = "pick up the red cup and place it in the bowl " * 40
    n = tiny.count_tokens(words)
    assert n > 192
    with pytest.raises(ValidationFailure) as err:
        tiny(frames(1, 0), [words])
    assert err.value.field == "instruction"
    assert err.value.envelope.expected == "at most 192 tokens"
    assert err.value.envelope.received == f"{n} tokens"
    with pytest.raises(ValidationFailure, match="instruction"):
        tiny(frames(1, 0), ["   "])


def test_bad_images_are_rejected(tiny):
    with pytest.raises(ValidationFailure, match="head_images"):
        tiny(frames(1, 0).float(), [SHORT])
    with pytest.raises(ValidationFailure, match="head_images"):
        tiny(frames(2, 0), [SHORT])


def test_special_token_text_cannot_inject_an_image_slot(tiny):
    text = f"put {tiny_qwen.IMAGE_PAD} here"
    inputs, _, lengths = tiny.encode(frames(1, 0), [text])
    assert int((inputs["input_ids"] == tiny.vlm.config.image_token_id).sum()) == 96
    assert int(tiny(frames(1, 0), [text]).mask.sum()) == lengths[0]


def test_backend_stays_frozen(tiny):
    tiny.train()
    assert not tiny.training and not tiny.vlm.training
    assert not any(p.requires_grad for p in tiny.parameters())
    wrapper = torch.nn.ModuleDict({"vlm": tiny}).train()
    assert wrapper.training and not tiny.vlm.training


# ----------------------------------------------------------------------------- MiniLM


def test_minilm_states_are_7x384_and_deterministic(minilm):
    assert isinstance(minilm, GroundingBackend) and minilm.sees_image is False
    a = minilm(None, [SHORT, LONG])
    assert a.states.shape == (2, 7, 192, 384)
    assert a.mask.sum(1).tolist() == [minilm.count_tokens(SHORT), minilm.count_tokens(LONG)]
    b = minilm(frames(2, 9), [SHORT, LONG])  # the image is accepted and ignored
    torch.testing.assert_close(a.states, b.states, rtol=0, atol=0)
    single = minilm(None, [LONG])
    torch.testing.assert_close(a.states[1:], single.states, rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------- config & presets


def test_every_preset_builds_or_counts_on_meta():
    for name in VLM_PRESETS:
        cfg = VLM_PRESETS.get(name)
        hf = vlm_config_for_meta(cfg)
        text = getattr(hf, "text_config", hf)
        assert cfg.num_states == text.num_hidden_layers + 1 and cfg.hidden_size == text.hidden_size
        assert count_vlm_params(cfg) > 0
        if cfg.backend == "qwen3_5" and cfg.path is None:
            with pytest.raises(ConfigError, match="path"):
                build_grounding(cfg)
        else:
            backend = build_grounding(cfg)
            assert (backend.num_states, backend.hidden_size) == (cfg.num_states, cfg.hidden_size)
    paper = VLM_PRESETS.get("paper")
    assert paper.num_states == 25 and paper.hidden_size == 2048
    assert abs(count_vlm_params(paper) - PAPER_VLM_PARAMS) / PAPER_VLM_PARAMS < 0.01
    assert VLM_PRESETS.get("small").num_states == 7


def test_wrong_preset_name_suggests_closest():
    with pytest.raises(UnknownNameError, match="Did you mean 'paper'"):
        VLM_PRESETS.get("papr")


def test_config_validation_and_round_trip(tmp_path):
    cfg = VLM_PRESETS.get("debug")
    assert VLMConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="backend"):
        VLMConfig(backend="clip")
    with pytest.raises(ConfigError, match="text_window"):
        VLMConfig(backend="tiny_qwen3_5", text_window=0)
    with pytest.raises(ConfigError, match="num_states"):
        VLMConfig(backend="tiny_qwen3_5", num_states=25)  # the tiny model has 5
    with pytest.raises(ConfigError, match="path"):
        VLMConfig(backend="qwen3_5", path=str(tmp_path))  # no config.json there
    with pytest.raises(ConfigError, match="bogus"):
        VLMConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    # explicit shapes for a path that lives on another machine are trusted
    remote = VLMConfig(backend="qwen3_5", path="/models/elsewhere", num_states=25, hidden_size=2048)
    assert remote.num_states == 25
    assert vlm_preset("paper", path=None, text_window=64).text_window == 64
