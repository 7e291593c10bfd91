"""Fixtures shared by the services tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def debug_policy():
    """The debug preset with random weights, built once per session (tens of seconds on a busy
    2-core machine): the in-process stack and the real-model hostile cases share it."""
    import torch

    from geact_server.policy import Policy

    torch.set_num_threads(1)
    return Policy.from_preset("debug", seed=0)
