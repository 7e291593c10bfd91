"""Which package may import which (pyproject.toml's import-linter contracts, drawn in
docs/architecture.md): checked here too, so a layering violation fails pytest even outside `make lint`."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports(*args: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("lint-imports")
    cmd = [str(exe)] if exe.is_file() else [shutil.which("lint-imports") or "lint-imports"]
    # this checkout's packages, whatever else the environment has installed (geact_proto lives in proto/)
    path = os.pathsep.join([str(ROOT), str(ROOT / "proto"), os.environ.get("PYTHONPATH", "")])
    return subprocess.run([*cmd, "--no-cache", *args], cwd=ROOT, capture_output=True, text=True, timeout=240,
                          env={**os.environ, "PYTHONPATH": path})


def test_import_contracts_are_kept():
    out = _lint_imports()
    assert out.returncode == 0, (out.stdout + out.stderr)[-4000:]
    assert "0 broken" in out.stdout, out.stdout[-2000:]


def test_lint_imports_sees_this_tree(tmp_path):
    """Not vacuous: a contract this tree breaks (geact_server imports geact_proto) is reported broken."""
    cfg = tmp_path / "broken.toml"
    cfg.write_text('[tool.importlinter]\nroot_packages = ["geact_server", "geact_proto"]\n\n'
                   '[[tool.importlinter.contracts]]\nname = "must break"\ntype = "forbidden"\n'
                   'source_modules = ["geact_server"]\nforbidden_modules = ["geact_proto"]\n')
    out = _lint_imports("--config", str(cfg))
    assert out.returncode != 0 and "must break BROKEN" in out.stdout, (out.stdout + out.stderr)[-2000:]
