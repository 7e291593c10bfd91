"""geact_proto must stay installable on a robot alone: importing it pulls no torch (section 5.4)."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import sys
import geact_proto
from geact_proto import codec, constants, embodiments, errors, keys, schemas, zconfig
heavy = sorted(m for m in ("torch", "transformers", "diffusers", "zenoh", "fastapi") if m in sys.modules)
assert not heavy, heavy
"""


def test_import_pulls_no_torch() -> None:
    result = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_no_pickle_anywhere() -> None:
    import pathlib

    import geact_proto

    root = pathlib.Path(geact_proto.__file__).parent
    for path in root.rglob("*.py"):
        text = path.read_text()
        assert "import pickle" not in text and "import torch" not in text, path
