"""Suite-wide settings: offline hub, one torch thread (2 shared cores: two threads contending with
another process made small models 10-30x slower in our measurements), deterministic seeds."""

import os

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


def pytest_collection_modifyitems(config, items):
    """`gpu` tests skip without CUDA; `slow` tests (long sweeps, e.g. the 20-seed expert sweep and
    the second DDP phase) run only with `-m slow` or GEACT_SLOW=1, keeping `make test` short."""
    try:
        import torch
        has_gpu = torch.cuda.is_available()
    except ImportError:
        has_gpu = False
    run_slow = "slow" in (config.getoption("-m") or "") or os.environ.get("GEACT_SLOW") == "1"
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    skip_slow = pytest.mark.skip(reason="slow: run with -m slow or GEACT_SLOW=1")
    for item in items:
        if "gpu" in item.keywords and not has_gpu:
            item.add_marker(skip_gpu)
        if "slow" in item.keywords and not run_slow:
            item.add_marker(skip_slow)
