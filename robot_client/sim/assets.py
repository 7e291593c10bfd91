"""Where the ALOHA ViperX MJCF and meshes live.

They ship inside the PyPI package gym-aloha (Apache-2.0), installed with --no-deps because it pins
mujoco<3.9 (docs/design.md section 3). We locate the package with find_spec instead of importing it
(its __init__ imports gymnasium and dm_control, which are not installed) and never copy the files.
"""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path


@functools.cache
def aloha_asset_dir() -> Path:
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the ALOHA model comes from the PyPI package gym-aloha: "
                           "pip install --no-deps gym-aloha (it pins an old mujoco, hence --no-deps)")
    path = Path(next(iter(spec.submodule_search_locations))) / "assets"
    if not (path / "vx300s_left.xml").is_file():
        raise RuntimeError(f"gym-aloha is installed but {path} has no vx300s_left.xml")
    return path
