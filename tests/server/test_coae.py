"""CoAE (paper Sec. 3.1): presets, token shapes, standardization, the exact DC-AE transfer, eq. 2, teachers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from diffusers import AutoencoderDC

from geact_server.models.coae import CoAE, ShapeError, pool_teacher_to_grid
from geact_server.models.coae_config import COAE_PRESETS, CoAEConfig, TeacherSpec
from geact_server.models.coae_transfer import LATENT_DEPENDENT_KEYS, expand_latent_channels, load_dcae
from geact_server.registry import UnknownNameError
from geact_server.validation import ConfigError

H, W = 256, 384


def _images(b: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, H, W, generator=g) * 2 - 1


def _model(name: str, **overrides) -> CoAE:
    torch.manual_seed(0)
    cfg = COAE_PRESETS.get(name)
    if overrides:
        cfg = CoAEConfig.from_dict({**cfg.to_dict(), **overrides})
    return CoAE(cfg).eval()


# --------------------------------------------------------------------------------------- presets / config


@pytest.mark.parametrize("name", COAE_PRESETS.names())
def test_every_preset_builds_with_64x_and_24_tokens(name):
    cfg = COAE_PRESETS.get(name)
    assert cfg.spatial_factor == 64 and cfg.latent_grid == (4, 6) and cfg.tokens_per_frame == 24
    big = name in ("paper", "f64c128")
    if big:
        with torch.device("meta"):
            model = CoAE(cfg)
    else:
        model = CoAE(cfg)
    n = model.num_params()
    expected = {"paper": 691e6, "f64c128": 677e6, "small": 1.6e6, "sim": 3.8e6, "debug": 0.41e6}[name]
    assert abs(n - expected) / expected < (0.01 if big else 0.03), n
    assert set(model.align_heads) == {t.name for t in cfg.teachers}
    assert model.ae.spatial_compression_ratio * cfg.space_to_depth == 64


def test_space_to_depth_runs_the_dc_ae_at_reduced_resolution():
    """sim: the 8x8 patches are folded into 192 channels before the DC-AE and unfolded after it, so
    the network never sees the full-resolution frame but the frame still maps to 24 tokens."""
    cfg = COAE_PRESETS.get("sim")
    model = CoAE(cfg).eval()
    assert cfg.space_to_depth == 8 and model.ae.encoder.conv_in.in_channels == 3 * 64
    seen = []
    hook = model.ae.encoder.register_forward_pre_hook(lambda _m, a: seen.append(tuple(a[0].shape)))
    x = torch.rand(2, 3, 256, 384) * 2 - 1
    with torch.no_grad():
        recon, tokens = model(x)
    hook.remove()
    assert seen == [(2, 192, 32, 48)]
    assert tokens.shape == (2, 24, 64) and recon.shape == x.shape
    with pytest.raises(ConfigError, match="space_to_depth"):
        CoAEConfig.from_dict({**cfg.to_dict(), "space_to_depth": 3})


def test_paper_is_f64c128_with_512_latents():
    paper, src = COAE_PRESETS.get("paper"), COAE_PRESETS.get("f64c128")
    assert paper.latent_channels == 512 and src.latent_channels == 128
    assert paper.block_out_channels == (128, 256, 512, 512, 1024, 1024, 2048)
    assert paper.encoder_layers_per_block == (0, 4, 8, 2, 2, 2, 2)
    assert paper.decoder_layers_per_block == (0, 5, 10, 2, 2, 2, 2)
    assert paper.decoder_norm_types == ("batch_norm",) * 3 + ("rms_norm",) * 4
    assert paper.decoder_act_fns == ("relu",) * 3 + ("silu",) * 4
    assert paper.diffusers_kwargs() | {"latent_channels": 128} == src.diffusers_kwargs()


def test_wrong_preset_name_suggests_the_closest():
    with pytest.raises(UnknownNameError, match="Did you mean 'small'"):
        COAE_PRESETS.get("smal")


def test_config_json_round_trip():
    cfg = COAE_PRESETS.get("paper")
    again = CoAEConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg and again.teachers[0] == TeacherSpec("siglip2", 2048, 96, (8, 12))


def test_config_module_imports_neither_torch_nor_diffusers():
    code = ("import sys, geact_server.models.coae_config as c; c.COAE_PRESETS.get('paper'); "
            "print(sorted(m for m in ('torch', 'diffusers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", (out.stdout, out.stderr)


@pytest.mark.parametrize(
    "field, value",
    [
        ("image_size", [250, 384]),
        ("latent_channels", 0),
        ("latent_channels", 48),          # does not divide the last width 128 (latent shortcuts)
        ("encoder_layers_per_block", [0, 1, 1]),
        ("decoder_layers_per_block", [0, 1, 0, 1, 1, 1, 1]),  # would silently drop a 2x stage
        ("decoder_norm_types", ["batch_norm"] * 3 + ["layer_norm"] * 4),
        ("teachers", [{"name": "t", "dim": 8, "tokens": 97}]),  # prime count: no grid near 2:3
        ("bogus_field", 1),
    ],
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ConfigError) as err:
        CoAEConfig.from_dict({**COAE_PRESETS.get("small").to_dict(), field: value})
    assert err.value.field == field and field in str(err.value)


# --------------------------------------------------------------------------------------- encode / decode


@pytest.mark.parametrize("name", ["small", "debug"])
def test_encode_decode_shapes(name):
    model = _model(name)
    c = model.cfg.latent_channels
    with torch.no_grad():
        tokens = model.encode(_images(2))
        assert tokens.shape == (2, 24, c)
        assert model.decode(tokens).shape == (2, 3, H, W)
        # Row-major (h, w) token order: token i*6+j is latent pixel (i, j).
        raw = model.ae.encode(_images(2)).latent
        assert torch.equal(tokens[:, 1 * 6 + 4], raw[:, :, 1, 4])


def test_uint8_paths():
    model = _model("debug")
    frames = np.random.default_rng(0).integers(0, 256, (3, H, W, 3), dtype=np.uint8)
    tokens = model.encode_uint8(frames)
    assert tokens.shape == (3, 24, 16) and torch.equal(tokens, model.encode_uint8(torch.from_numpy(frames)))
    out = model.decode_uint8(tokens)
    assert out.dtype == torch.uint8 and out.shape == (3, H, W, 3)
    # The uint8 <-> [-1, 1] conversions are exact inverses.
    assert torch.equal(CoAE.images_to_frames(CoAE.frames_to_images(frames)), torch.from_numpy(frames))


def test_latent_stats_standardize_and_travel_in_checkpoints(tmp_path):
    model = _model("debug")
    x = _images(2)
    with torch.no_grad():
        raw = model.encode(x, standardize=False)
        mean, std = torch.randn(16), torch.rand(16) + 0.5
        model.set_latent_stats(mean, std)
        tokens = model.encode(x)
        torch.testing.assert_close(tokens, (raw - mean) / std)
        torch.testing.assert_close(model.decode(tokens), model.decode(raw, standardized=False))
    assert {"latent_mean", "latent_std"} <= set(model.state_dict())
    again = CoAE.load(model.save(tmp_path / "ckpt")).eval()
    assert torch.equal(again.latent_std, model.latent_std)
    with torch.no_grad():
        torch.testing.assert_close(again.encode(x), tokens)
    with pytest.raises(ValueError, match="std"):
        model.set_latent_stats(mean, torch.zeros(16))
    with pytest.raises(ShapeError, match=r"mean expected shape \[16\]"):
        model.set_latent_stats(torch.zeros(15), std)


def test_standalone_save_and_policy_checkpoint_share_one_weight_layout(tmp_path):
    """CoAE.save's coae.safetensors and a policy checkpoint's (geact_server.checkpoint) hold the same
    tensors under the same names (the CoAE state dict: ae.*, latent stats, align_heads.*); they differ
    only around it (config file, safetensors metadata, optional half-precision parameters)."""
    from safetensors.torch import load_file

    shipped = Path(__file__).resolve().parents[2] / "checkpoints" / "sim"
    cfg = CoAEConfig.from_dict(json.loads((shipped / "config.json").read_text())["coae"])
    mine = load_file(str(CoAE(cfg).save(tmp_path / "coae") / "coae.safetensors"))
    theirs = load_file(str(shipped / "coae.safetensors"))
    assert {k: v.shape for k, v in mine.items()} == {k: v.shape for k, v in theirs.items()}
    with torch.device("meta"):
        model = CoAE(cfg)
    model.load_state_dict(theirs, strict=True, assign=True)


def test_bad_shapes_name_the_argument():
    model = _model("debug")
    with pytest.raises(ShapeError, match=r"images expected float \[B, 3, 256, 384\].*got shape \[1, 3, 128, 128\]"):
        model.encode(torch.zeros(1, 3, 128, 128))
    with pytest.raises(ShapeError, match=r"tokens expected float \[B, 24, 16\].*got shape \[1, 23, 16\]"):
        model.decode(torch.zeros(1, 23, 16))
    with pytest.raises(ShapeError, match=r"frames expected uint8 \[B, 256, 384, 3\].*dtype torch.float32"):
        model.encode_uint8(torch.zeros(1, H, W, 3))
    with pytest.raises(ShapeError, match="frames expected"):
        model.encode_uint8(np.zeros((1, 3, H, W), np.uint8))


# --------------------------------------------------------------------------------------- DC-AE transfer


def _tiny_dcae(latent: int, seed: int = 0) -> AutoencoderDC:
    """The `small` layout with `latent` channels and random weights (norm affine/BN stats randomized too)."""
    from tests.fixtures.models import random_dcae

    return random_dcae(COAE_PRESETS.get("small"), latent, seed)


def test_copy_transfer_is_exactly_function_preserving():
    src = _tiny_dcae(8)                      # C_last 128: group 16 -> 4, as 2048: 128 -> 512 in the paper
    dst = expand_latent_channels(src, 32, init="copy").eval()
    changed = {k for k, v in src.state_dict().items() if v.shape != dst.state_dict()[k].shape}
    assert changed == set(LATENT_DEPENDENT_KEYS)
    assert dst.encoder.out_shortcut_average_group_size == 4 and dst.decoder.in_shortcut_repeats == 4
    x = torch.rand(2, 3, 64, 128, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        z_old, z_new = src.encode(x).latent, dst.encode(x).latent
        torch.testing.assert_close(z_new, z_old.repeat_interleave(4, dim=1), atol=1e-5, rtol=1e-5)
        y_old = src.decode(z_old).sample
        torch.testing.assert_close(dst.decode(z_new).sample, y_old, atol=1e-5, rtol=1e-5)
        # The decoder alone is exact too: it reads k identical copies as the old channel.
        torch.testing.assert_close(dst.decode(z_old.repeat_interleave(4, dim=1)).sample, y_old, atol=1e-5, rtol=1e-5)
    # The source is untouched and shares no storage with the result.
    assert src.encoder.conv_out.weight.shape[0] == 8
    w_src, w_dst = src.encoder.down_blocks[1][0].conv1.weight, dst.encoder.down_blocks[1][0].conv1.weight
    assert torch.equal(w_src, w_dst) and w_src.data_ptr() != w_dst.data_ptr()
    with pytest.raises(ValueError, match="multiple"):
        expand_latent_channels(src, 12)


def test_transfer_perturb_breaks_the_symmetry():
    src = _tiny_dcae(8)
    dst = expand_latent_channels(src, 32, init="copy", perturb=1e-2, generator=torch.Generator().manual_seed(0)).eval()
    x = torch.rand(1, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        z = dst.encode(x).latent.unflatten(1, (8, 4))          # [B, old, k, h, w]
        assert (z[:, :, 0] - z[:, :, 1]).abs().max() > 0


def test_save_load_dcae_and_coae_from_dcae(tmp_path):
    src = _tiny_dcae(8)
    src.save_pretrained(tmp_path / "dcae")
    loaded = load_dcae(tmp_path / "dcae").eval()
    x = _images(1)
    with torch.no_grad():
        z_old = src.encode(x).latent
        torch.testing.assert_close(loaded.encode(x).latent, z_old)
        coae = CoAE.from_dcae(tmp_path / "dcae", COAE_PRESETS.get("small"), init="copy").eval()
        tokens = coae.encode(x)
        torch.testing.assert_close(tokens, z_old.repeat_interleave(4, dim=1).flatten(2).transpose(1, 2),
                                   atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(coae.decode(tokens), src.decode(z_old).sample, atol=1e-5, rtol=1e-5)
    assert CoAEConfig.from_dcae_config(loaded.config, latent_channels=32) == COAE_PRESETS.get("small")
    with pytest.raises(FileNotFoundError, match="not a local directory"):
        load_dcae(tmp_path / "missing")
    with pytest.raises(ConfigError, match="decoder_layers_per_block"):
        CoAE.from_dcae(src, CoAEConfig.from_dict({**COAE_PRESETS.get("small").to_dict(),
                                                  "decoder_layers_per_block": [0, 2, 1, 1, 1, 1, 1]}))


# --------------------------------------------------------------------------------------- alignment (eq. 2)


def _aligned_model() -> CoAE:
    teachers = [TeacherSpec("dense", 12, 24), TeacherSpec("semantic", 20, 96, weight=0.5)]
    return _model("debug", teachers=[t.__dict__ for t in teachers])


def test_alignment_loss_zero_at_head_output_and_grads_flow():
    model = _aligned_model()
    assert model.cfg.teacher_grid("semantic") == (8, 12)          # inferred from 96 tokens at 2:3
    x = _images(2)
    tokens = model.encode(x)
    with torch.no_grad():
        dense = model.align_heads["dense"](tokens)                                      # [2, 24, 12]
        # An 8x12 teacher map that is the head output replicated 2x2 pools back to it exactly.
        sem = model.align_heads["semantic"](tokens).unflatten(1, (4, 6))
        sem = sem.repeat_interleave(2, 1).repeat_interleave(2, 2).flatten(1, 2)          # [2, 96, 20]
    total, per = model.alignment_loss(tokens, {"dense": dense, "semantic": sem})
    assert set(per) == {"dense", "semantic"} and total.abs() < 1e-5

    feats = {"dense": torch.randn(2, 24, 12), "semantic": torch.randn(2, 96, 20)}
    total, per = model.alignment_loss(tokens, feats, weights={"dense": 2.0})
    torch.testing.assert_close(total, 2.0 * per["dense"] + 0.5 * per["semantic"])
    total.backward()
    assert model.align_heads["semantic"].fc1.weight.grad.abs().sum() > 0
    assert model.ae.encoder.conv_out.weight.grad.abs().sum() > 0     # reaches the encoder


def test_alignment_loss_rejects_bad_teacher_inputs():
    model = _aligned_model()
    tokens = torch.zeros(2, 24, 16)
    with pytest.raises(ShapeError, match=r"teacher_feats\['dense'\] expected \[2, 24, 12\]"):
        model.alignment_loss(tokens, {"dense": torch.zeros(2, 24, 13)})
    with pytest.raises(UnknownNameError, match="Did you mean 'dense'"):
        model.alignment_loss(tokens, {"dens": torch.zeros(2, 24, 12)})
    with pytest.raises(ShapeError, match="tokens expected"):
        model.alignment_loss(torch.zeros(2, 25, 16), {"dense": torch.zeros(2, 24, 12)})


def test_pool_teacher_to_grid_is_an_area_mean():
    feats = torch.arange(16 * 24, dtype=torch.float32).view(1, 16 * 24, 1)
    pooled = pool_teacher_to_grid(feats, (16, 24), (4, 6))
    assert pooled.shape == (1, 24, 1)
    assert pooled[0, 0, 0] == feats.view(16, 24)[:4, :4].mean()


# --------------------------------------------------------------------------------------- teachers


def _tiny_hf_models():
    from transformers import (
        Dinov2Config,
        Dinov2Model,
        Dinov2WithRegistersConfig,
        Dinov2WithRegistersModel,
        DINOv3ViTConfig,
        DINOv3ViTModel,
        Siglip2VisionConfig,
        Siglip2VisionModel,
        VJEPA2Config,
        VJEPA2Model,
    )

    tiny = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=32)
    return {
        "dinov2": lambda: Dinov2Model(Dinov2Config(**tiny, image_size=64)),
        "dinov2_registers": lambda: Dinov2WithRegistersModel(
            Dinov2WithRegistersConfig(**tiny, image_size=64, num_register_tokens=2)),
        "dinov3": lambda: DINOv3ViTModel(DINOv3ViTConfig(**tiny, image_size=64, num_register_tokens=4)),
        "siglip2": lambda: Siglip2VisionModel(Siglip2VisionConfig(**tiny, num_patches=16)),
        "vjepa2": lambda: VJEPA2Model(VJEPA2Config(
            **tiny, crop_size=64, frames_per_clip=2, tubelet_size=2, pred_hidden_size=16,
            pred_num_hidden_layers=1, pred_num_attention_heads=2, pred_num_mask_tokens=2)),
    }


@pytest.mark.parametrize("kind", ["dinov2", "dinov2_registers", "dinov3", "siglip2", "vjepa2"])
def test_hf_teacher_from_local_dir_is_frozen_and_drops_prefix_tokens(kind, tmp_path):
    from geact_server.models.teachers import HFVisionTeacher

    torch.manual_seed(0)
    _tiny_hf_models()[kind]().save_pretrained(tmp_path / kind)
    teacher = HFVisionTeacher.from_local_dir(tmp_path / kind, kind)
    teacher.train()                                             # stays frozen
    assert not teacher.training and not teacher.model.training
    assert not any(p.requires_grad for p in teacher.parameters())
    feats = teacher.features(_images(1))
    assert feats.shape == (1, 8 * 12, 32) and not feats.requires_grad   # CLS/registers dropped
    spec = teacher.spec((H, W))
    assert spec == TeacherSpec(kind, 32, 96, (8, 12))

    if kind != "dinov2_registers":
        return  # one CoAE round trip through a real teacher is enough
    model = CoAE(COAE_PRESETS.get("debug").with_teachers([spec]))
    total, _ = model.alignment_loss(model.encode(_images(1)), {kind: feats})
    total.backward()
    assert model.align_heads[kind].fc2.weight.grad is not None
    with pytest.raises(FileNotFoundError):
        HFVisionTeacher.from_local_dir(tmp_path / "nothing", "x")
