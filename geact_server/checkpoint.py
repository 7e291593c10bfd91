"""Policy checkpoints: a directory with the config, one safetensors file per trained component,
the normalization stats and a manifest with versions and file hashes.

    config.json          PolicyConfig.to_dict()
    coae.safetensors     CoAE weights + latent statistics
    svp.safetensors      SVP (incl. layer gate and null-text tokens)
    idm.safetensors      IDM
    norm.safetensors     per-embodiment state/action mean/std
    manifest.json        geact / torch / protocol versions, sha256 of every file

The frozen VLM is not copied: it loads from its own local directory (config `vlm.path`), or is
rebuilt deterministically from its seed (debug) or from the offline MiniLM package (small).
safetensors holds only tensors, so loading a checkpoint never executes code (unlike torch.load).
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from geact_proto import PROTOCOL_VERSION

from geact_server.normalization import NormStats
from geact_server.presets import PolicyConfig

FORMAT = "geact-checkpoint/1"
COMPONENTS = ("coae", "svp", "idm")


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing a file, has a bad hash or an unknown format."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _state(module: torch.nn.Module, dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
    """The state dict on CPU; with `dtype`, parameters are cast to it (buffers such as the latent
    statistics keep their precision: they are few, and they set the latent scale everywhere)."""
    params = {k for k, _ in module.named_parameters()}
    # clone: safetensors refuses tensors that share storage (e.g. expanded or tied views)
    return {k: (v.detach().to(dtype) if dtype is not None and k in params and v.is_floating_point() else v.detach())
            .cpu().contiguous().clone() for k, v in module.state_dict().items()}


def save_policy(policy, directory: str | Path, dtype: torch.dtype | None = None) -> Path:
    """Write the checkpoint directory; `dtype` (e.g. torch.float16) stores the weights smaller,
    and loading casts them back to float32."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(policy.cfg.to_dict(), indent=2))
    for name in COMPONENTS:
        if getattr(policy, name) is None:
            raise CheckpointError(f"cannot save a partial policy: component {name!r} was not built")
        save_file(_state(getattr(policy, name), dtype), str(out / f"{name}.safetensors"), metadata={"format": FORMAT})
    norm = {}
    for emb, stats in policy.norm.items():
        norm.update(stats.to_tensors(emb))
    save_file(norm, str(out / "norm.safetensors"), metadata={"format": FORMAT})
    import geact_server  # noqa: F401  (version lookup below)
    from importlib.metadata import PackageNotFoundError, version

    def _ver(pkg: str) -> str:
        try:
            return version(pkg)
        except PackageNotFoundError:
            return "unknown"

    files = ["config.json", *(f"{n}.safetensors" for n in COMPONENTS), "norm.safetensors"]
    manifest = {"format": FORMAT, "model": policy.model_name, "preset": policy.cfg.name,
                "protocol": PROTOCOL_VERSION, "created_unix": int(time.time()),
                "versions": {"geact": _ver("geact"), "torch": torch.__version__, "diffusers": _ver("diffusers"),
                             "transformers": _ver("transformers")},
                "sha256": {f: _sha256(out / f) for f in files}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return out


# The checkpoint that ships with the repository (trained by `geact recipe sim`, docs/recipe.md):
# what `geact serve` and `make demo` serve when given neither --preset nor --checkpoint.
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED_NAME = "sim"


def shipped_checkpoint(root: Path = SHIPPED_DIR) -> Path | None:
    """checkpoints/sim when present, else the newest checkpoint under checkpoints/, else None."""
    if (root / SHIPPED_NAME / "manifest.json").is_file():
        return root / SHIPPED_NAME
    found = sorted(root.glob("*/manifest.json"), key=lambda p: p.stat().st_mtime, reverse=True)
    return found[0].parent if found else None


def read_manifest(directory: str | Path) -> dict:
    path = Path(directory) / "manifest.json"
    if not path.is_file():
        raise CheckpointError(f"{directory}: not a geact checkpoint (no manifest.json)")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise CheckpointError(f"{path}: format expected {FORMAT!r}, got {manifest.get('format')!r}")
    return manifest


def load_policy(directory: str | Path, verify: bool = True, components=("coae", "vlm", "svp", "idm")):
    from geact_server.policy import Policy, _component

    root = Path(directory)
    manifest = read_manifest(root)
    for fname, digest in manifest["sha256"].items():
        f = root / fname
        if not f.is_file():
            raise CheckpointError(f"{f}: missing (listed in manifest.json)")
        if verify and _sha256(f) != digest:
            raise CheckpointError(f"{f}: sha256 differs from manifest.json (file changed or truncated)")
    cfg = PolicyConfig.from_dict(json.loads((root / "config.json").read_text()))
    norm_t = load_file(str(root / "norm.safetensors"))
    norm = {emb: NormStats.from_tensors(norm_t, emb) for emb in cfg.embodiments}
    # The trained components are built on the meta device (no memory, no random init: the weights
    # come from the files), then take the loaded tensors as their own (assign=True).
    policy = Policy(cfg, norm=norm, components=[c for c in components if c not in COMPONENTS])
    for name in COMPONENTS:
        if name not in components:
            continue
        with torch.device("meta"):
            module = _component(name, cfg)
        path = root / f"{name}.safetensors"
        state = {k: v.float() if v.is_floating_point() else v for k, v in load_file(str(path)).items()}
        missing, unexpected = module.load_state_dict(state, strict=False, assign=True)
        if missing or unexpected:
            raise CheckpointError(f"{path}: missing keys {missing[:5]}, unexpected keys {unexpected[:5]}")
        # non-persistent buffers (e.g. the SVP's fixed position table) are rebuilt, not stored
        for sub in module.modules():
            if any(b.is_meta for b in sub.buffers(recurse=False)):
                if not hasattr(sub, "rebuild_buffers"):
                    raise CheckpointError(f"{path}: {type(sub).__name__} has buffers that are neither stored "
                                          "nor rebuilt (define rebuild_buffers)")
                sub.rebuild_buffers()
        setattr(policy, name, module)
    policy.components = tuple(c for c in ("coae", "vlm", "svp", "idm") if c in components)
    policy.eval()
    return policy
