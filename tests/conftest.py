"""Suite-wide settings: offline hub, one torch thread (2 shared cores: two threads contending with
another process made small models 10-30x slower in our measurements), deterministic seeds."""

import os
import shutil
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

# Shared fixtures live in tests/fixtures/ (pytest reads pytest_plugins only in this rootdir conftest);
# the other conftest files hold hooks and markers only. Plain helpers there are imported directly.
pytest_plugins = [
    "tests.fixtures.messages",  # embodiment (every registered one)
    "tests.fixtures.policies",  # debug_policy (session)
    "tests.fixtures.standin",  # standin, dead_url
]


def pytest_configure(config):
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:  # the proto-only install has no torch
        pass
    _hypothesis_home_in_tmp(config)


def _hypothesis_home_in_tmp(config) -> None:
    """Hypothesis keeps caches (scanned constants, unicode tables) in ./.hypothesis even with
    database=None (tests/fixtures/strategies.py): tests write nothing into the repository, so its
    home is a temporary folder, removed at the end of the session."""
    try:
        from hypothesis.configuration import set_hypothesis_home_dir
    except ImportError:  # the proto-only install has no hypothesis
        return
    home = tempfile.mkdtemp(prefix="geact-hypothesis-")
    set_hypothesis_home_dir(home)
    config.add_cleanup(lambda: shutil.rmtree(home, ignore_errors=True))


def pytest_collection_modifyitems(config, items):
    """`gpu` tests skip without CUDA; `slow` tests (long sweeps, e.g. the 20-seed expert sweep and
    the second DDP phase) run only with `-m slow` or GEACT_SLOW=1 (`make test-slow`), keeping
    `make test` short."""
    try:
        import torch
        has_gpu = torch.cuda.is_available()
    except ImportError:
        has_gpu = False
    run_slow = "slow" in (config.getoption("-m") or "") or os.environ.get("GEACT_SLOW") == "1"
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device: a paper-scale check that only means something on a "
                                       "GPU (none on the CPU-only CI machine)")
    skip_slow = pytest.mark.skip(reason="slow (> ~20 s on 2 cores): `make test-slow` runs it (CI does, after "
                                        "`make test`), or -m slow / GEACT_SLOW=1")
    for item in items:
        if "gpu" in item.keywords and not has_gpu:
            item.add_marker(skip_gpu)
        if "slow" in item.keywords and not run_slow:
            item.add_marker(skip_slow)
