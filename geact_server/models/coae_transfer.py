"""DC-AE -> CoAE weight transfer (paper Sec. 3.1: "We initialize CoAE from the 128-channel DC-AE by
transferring its compatible weights, while expanding the latent width to 512 channels and randomly
initializing the newly introduced parameters").

Going from L to L' = k*L latent channels changes exactly three tensors of diffusers' `AutoencoderDC`:
`encoder.conv_out.{weight,bias}` and `decoder.conv_in.weight`. Two parameter-free shortcuts change
with them (diffusers/models/autoencoders/autoencoder_dc.py):

* encoder out shortcut: `z[c] = conv_out(h)[c] + mean(h[c*G : (c+1)*G])`, G = C_last // L
  (16 -> 4 for 2048 channels, 128 -> 512 latents);
* decoder in shortcut: `h = conv_in(z) + z.repeat_interleave(R, dim=1)`, R = C_last // L.

Every other tensor has the same shape in both models and is copied. Old latent channel c sits at new
channel c*k: the shortcut group of new channel c*k is the first quarter (1/k) of old channel c's group,
so this is the placement that keeps the shortcut structure. Two initializations of the three changed
tensors (`init`):

* ``"random"`` (default, the paper's): new channel c*k is old channel c exactly -- row c of conv_out
  and the bias are copied, and its centre tap gets `+1/G` on old channel c's group and `-1/G'` on its
  own new group, which swaps the new shortcut's average for the old one (the centre tap sees the same
  pixel; padding never touches it), so `z'[:, ::k] == z`; decoder conv_in column c*k is old column c.
  The k-1 other channels of every group (their encoder rows and bias, their decoder columns) are the
  newly introduced parameters and are drawn from PyTorch's default Conv2d init (kaiming-uniform,
  bound 1/sqrt(fan_in)) -- 3/4 of the 512 channels start as new features, not copies of DC-AE's.
  Reconstruction is not DC-AE's on day one (the new channels and the decoder's 4x-finer shortcut
  feed the decoder new inputs); CoAE training starts from there.
* ``"copy"`` (function-preserving, not the paper's): the new encoder emits every old channel k times
  (`z' = z.repeat_interleave(k, dim=1)`, same centre-tap correction on every copy) and decoder conv_in
  columns c*k+j get W[:, c] / k, so the k identical copies sum back to W[:, c] z_c and the new
  shortcut `repeat_interleave(R/k)` of the repeated latent equals the old one: `decode'(encode'(x)) ==
  decode(encode(x))` up to float rounding. It keeps DC-AE's reconstruction on day one, but starts the
  512 channels as four copies of 128 (the latent carries DC-AE's information, no more); `perturb > 0`
  adds noise to the copied encoder rows to break the symmetry (outputs then differ by O(perturb)).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # diffusers is imported where a model is built: config-only users start fast
    from diffusers import AutoencoderDC

# The only tensors whose shape depends on latent_channels (checked at run time, see below).
LATENT_DEPENDENT_KEYS = ("encoder.conv_out.weight", "encoder.conv_out.bias", "decoder.conv_in.weight")
TRANSFER_INITS = ("random", "copy")


def load_dcae(
    path: str | Path, *, subfolder: str | None = None, dtype: torch.dtype | None = None
) -> AutoencoderDC:
    """Load an `AutoencoderDC` from a local diffusers directory (config.json + weights); never downloads."""
    root = Path(path)
    folder = root / subfolder if subfolder else root
    if not folder.is_dir():
        raise FileNotFoundError(f"load_dcae: {str(folder)!r} is not a local directory (no hub downloads here)")
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(
            f"load_dcae: {str(folder)!r} has no config.json (expected a diffusers save_pretrained dir)"
        )
    kwargs = {"local_files_only": True}
    if subfolder:
        kwargs["subfolder"] = subfolder
    if dtype is not None:
        kwargs["torch_dtype"] = dtype
    from diffusers import AutoencoderDC

    return AutoencoderDC.from_pretrained(str(root), **kwargs)


def _plain(value):
    """Normalize config values (lists/tuples, nested) so two configs compare equal when they mean the same."""
    if isinstance(value, (list, tuple)):
        return tuple(_plain(v) for v in value)
    return value


def dcae_config_mismatches(ae: AutoencoderDC, expected: dict, ignore: tuple[str, ...] = ()) -> list[str]:
    """Return 'key: expected X, got Y' for every `AutoencoderDC` init argument where `ae` differs from `expected`.

    A str in a per-block field means "the same for every block" in diffusers, so it is broadcast first.
    """
    n_blocks = len(ae.config["encoder_block_out_channels"])
    out = []
    for key, want in expected.items():
        if key in ignore:
            continue
        got = ae.config.get(key)
        want_p, got_p = _plain(want), _plain(got)
        if key == "downsample_block_type":  # diffusers: anything but pixel_unshuffle is a strided conv
            want_p, got_p = (v if v == "pixel_unshuffle" else "conv" for v in (want_p, got_p))
        if isinstance(got_p, str) and isinstance(want_p, tuple):
            got_p = (got_p,) * n_blocks
        if isinstance(want_p, str) and isinstance(got_p, tuple):
            want_p = (want_p,) * n_blocks
        if want_p != got_p:
            out.append(f"{key}: expected {want!r}, got {got!r}")
    return out


def _default_conv_init(shape: tuple[int, ...], fan_in: int, generator: torch.Generator | None) -> torch.Tensor:
    """float64 U(-1/sqrt(fan_in), 1/sqrt(fan_in)): what `nn.Conv2d.reset_parameters` draws for weight
    (kaiming_uniform with a=sqrt(5)) and bias, here from an explicit generator."""
    bound = 1.0 / math.sqrt(fan_in)
    return (torch.rand(shape, generator=generator, dtype=torch.float64) * 2 - 1) * bound


def new_latent_channels_mask(old_latent_channels: int, new_latent_channels: int) -> torch.Tensor:
    """bool [L']: True on the channels `init="random"` introduces (every channel but c*k, c < L)."""
    k = new_latent_channels // old_latent_channels
    mask = torch.ones(new_latent_channels, dtype=torch.bool)
    mask[::k] = False
    return mask


def expand_latent_channels(
    src: AutoencoderDC,
    new_latent_channels: int,
    *,
    init: str = "random",
    perturb: float = 0.0,
    generator: torch.Generator | None = None,
) -> AutoencoderDC:
    """Return a new `AutoencoderDC` with `new_latent_channels` (an integer multiple k of the source's):
    every tensor of the source copied, and the three latent-width tensors built by `init` (module doc):
    "random" keeps old channel c at new channel c*k and randomly initializes the rest, "copy" repeats
    every old channel k times (exactly function-preserving). `generator` seeds the random parts.

    `src` is left untouched (the new model owns copies of all tensors).
    """
    if init not in TRANSFER_INITS:
        raise ValueError(f"expand_latent_channels: init must be one of {TRANSFER_INITS}, got {init!r}")
    if perturb and init != "copy":
        raise ValueError("expand_latent_channels: perturb only applies to init='copy' "
                         "(init='random' already starts the new channels from random weights)")
    old = int(src.config["latent_channels"])
    if new_latent_channels < old or new_latent_channels % old != 0:
        raise ValueError(
            f"expand_latent_channels: new_latent_channels must be a positive multiple of the source's {old}, "
            f"got {new_latent_channels}"
        )
    k = new_latent_channels // old
    c_enc = int(src.config["encoder_block_out_channels"][-1])
    c_dec = int(src.config["decoder_block_out_channels"][-1])
    enc_shortcut = bool(src.config["encoder_out_shortcut"])
    dec_shortcut = bool(src.config["decoder_in_shortcut"])
    if enc_shortcut and c_enc % new_latent_channels != 0:
        raise ValueError(
            f"expand_latent_channels: the encoder out shortcut averages groups of C_last // latent channels; "
            f"C_last={c_enc} is not divisible by new_latent_channels={new_latent_channels}"
        )
    if dec_shortcut and c_dec % new_latent_channels != 0:
        raise ValueError(
            f"expand_latent_channels: the decoder in shortcut repeats latents C_last // latent times; "
            f"C_last={c_dec} is not divisible by new_latent_channels={new_latent_channels}"
        )

    # Build on the meta device (no random init of ~700M params), then assign copied/derived tensors.
    new_config = {key: value for key, value in src.config.items() if not key.startswith("_")}
    new_config["latent_channels"] = new_latent_channels
    with torch.device("meta"):
        from diffusers import AutoencoderDC

        dst = AutoencoderDC.from_config(new_config)

    src_sd = src.state_dict()
    dst_shapes = {key: tuple(t.shape) for key, t in dst.state_dict().items()}
    changed = sorted(key for key, t in src_sd.items() if tuple(t.shape) != dst_shapes.get(key))
    if changed != sorted(LATENT_DEPENDENT_KEYS) or set(dst_shapes) != set(src_sd):
        raise RuntimeError(  # guards a future diffusers layout change: the math below assumes exactly these
            f"expand_latent_channels: expected only {LATENT_DEPENDENT_KEYS} to change shape, got {changed}"
        )
    sd = {key: t.detach().clone() for key, t in src_sd.items()}
    fresh = new_latent_channels_mask(old, new_latent_channels)          # [L'] True = newly introduced

    # Encoder conv_out: [L, C, kh, kw] -> [kL, C, kh, kw]; do the arithmetic in float64, cast back once.
    w_old = src_sd["encoder.conv_out.weight"]
    kh, kw = w_old.shape[-2:]
    if kh % 2 == 0 or kw % 2 == 0:
        raise RuntimeError(f"expand_latent_channels: conv_out kernel {kh}x{kw} has no centre tap")
    w = w_old.double().repeat_interleave(k, dim=0)                      # [L', C, kh, kw]
    b = src_sd["encoder.conv_out.bias"].double().repeat_interleave(k)   # [L']
    if enc_shortcut:
        g_old, g_new = c_enc // old, c_enc // new_latent_channels
        rows = torch.arange(new_latent_channels).unsqueeze(1)           # new latent c'  [L', 1]
        cols = torch.arange(c_enc).unsqueeze(0)                         # feature i      [1, C]
        add_old = (cols // g_old == rows // k).double() / g_old         # old group mean of c = c' // k
        sub_new = (cols // g_new == rows).double() / g_new              # new group mean of c'
        w[:, :, kh // 2, kw // 2] += add_old - sub_new
    if init == "random":
        n_new = int(fresh.sum())
        fan_in = int(w_old.shape[1]) * kh * kw
        w[fresh] = _default_conv_init((n_new, *w_old.shape[1:]), fan_in, generator)
        b[fresh] = _default_conv_init((n_new,), fan_in, generator)
    elif perturb > 0.0:
        noise = torch.randn(w.shape, generator=generator, dtype=torch.float64)
        w += perturb * w_old.double().std() * noise
    sd["encoder.conv_out.weight"] = w.to(w_old.dtype)
    sd["encoder.conv_out.bias"] = b.to(w_old.dtype)

    # Decoder conv_in: [C, L, kh, kw] -> [C, kL, kh, kw].
    wd_old = src_sd["decoder.conv_in.weight"]
    if init == "random":  # column c*k = old column c; the others are new
        wd = wd_old.double().repeat_interleave(k, dim=1)
        fan_in = new_latent_channels * wd_old.shape[2] * wd_old.shape[3]  # the new conv's own fan-in
        wd[:, fresh] = _default_conv_init((wd.shape[0], int(fresh.sum()), *wd.shape[2:]), fan_in, generator)
    else:  # each copy carries 1/k (copies sum back)
        wd = wd_old.double().repeat_interleave(k, dim=1) / k
    sd["decoder.conv_in.weight"] = wd.to(wd_old.dtype)

    dst.load_state_dict(sd, strict=True, assign=True)
    leftover = [name for name, t in list(dst.named_parameters()) + list(dst.named_buffers()) if t.is_meta]
    if leftover:
        raise RuntimeError(f"expand_latent_channels: tensors left on the meta device: {leftover}")
    return dst.train(src.training)
