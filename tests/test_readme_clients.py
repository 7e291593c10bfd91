"""The README's "Your own robot client" examples run as printed against a real `geact serve`:
the HTTP client and the Zenoh put/subscribe, with only the URL and the endpoint swapped for the
free ports this test serves on. A README example that drifts from the API fails here."""

from __future__ import annotations

import contextlib
import io
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from services.launcher import free_port
from tests.fixtures.network import endpoint, kill_group, popen, wait_for

ROOT = Path(__file__).resolve().parents[1]
HANG_S = 150.0  # only a stack that never becomes ready (or a client that never returns) reaches it


def readme_examples() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Your own robot client", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 2, f"expected the HTTP and the Zenoh example, found {len(blocks)} python blocks"
    return blocks


@pytest.mark.slow
def test_the_readme_clients_work_as_printed():
    http_example, zenoh_example = readme_examples()
    assert "http://127.0.0.1:8000" in http_example and "tcp/127.0.0.1:7447" in zenoh_example
    port, ep = free_port(), endpoint(free_port())
    url = f"http://127.0.0.1:{port}"
    p = popen([sys.executable, "-m", "services.cli", "serve", "--preset", "debug", "--http-port", str(port),
               "--zenoh-listen", ep], cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL,
              stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: httpx.get(f"{url}/readyz", timeout=1).status_code == 200, HANG_S, "the stack", 0.5)
        scope: dict = {}
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(http_example.replace("http://127.0.0.1:8000", url), "README:http", "exec"), scope)
            # the Zenoh example reuses `obs` from the first, as a reader running both would
            exec(compile(zenoh_example.replace("tcp/127.0.0.1:7447", ep), "README:zenoh", "exec"), scope)
        lines = out.getvalue().splitlines()
        assert lines[0].startswith("(52, 14) "), lines  # shape, execute_n, dt
        assert lines[1] == "(52, 14)", f"the Zenoh example printed {lines[1:]!r}, not a chunk's shape"
    finally:
        kill_group(p)
