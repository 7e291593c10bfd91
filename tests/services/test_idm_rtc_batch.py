"""The IDM worker's batches may hold guided (real-time chunking) and plain requests: each row's result
is the one it gets alone, plain rows take the plain sampler's call, and batch_key keeps the kinds
apart in the Batcher. The policy samples from zero noise here (idm_noise 0), so a row's chunk does
not depend on which noise draw of a batch it got."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geact_proto import ExecutionState, IdmRequest, ValidationFailure

from services.handlers import IdmHandler

TOL = 1e-5  # another batch shape moves float32 sums by ~1e-6 (tests/services/test_parity.py)


def _request(policy, seed: int, execution=None) -> IdmRequest:
    rng = np.random.default_rng(seed)
    c = policy.cfg
    n, ch = c.idm.tokens_per_frame, c.idm.latent_channels
    return IdmRequest(embodiment="aloha", latents=rng.normal(size=(3, 1, n, ch)).astype(np.float32),
                      future=rng.normal(size=(3, 6, n, ch)).astype(np.float32),
                      state=rng.normal(0, 0.1, 14).astype(np.float32), execution=execution)


@pytest.fixture
def handler(debug_policy, monkeypatch):
    monkeypatch.setattr(debug_policy, "cfg", dataclasses.replace(debug_policy.cfg, idm_noise=0.0))
    return IdmHandler(debug_policy)


def test_mixed_batch_equals_each_row_alone(handler, debug_policy):
    prev = np.random.default_rng(9).normal(size=(22, 14)).astype(np.float32)
    reqs = [_request(debug_policy, 0),
            _request(debug_policy, 1, ExecutionState(remaining_actions=prev, delay_steps=4)),
            _request(debug_policy, 2),
            _request(debug_policy, 3, ExecutionState(remaining_actions=prev[5:], delay_steps=0, max_guidance=2.0)),
            _request(debug_policy, 4, ExecutionState(remaining_actions=prev, delay_steps=6, jacobian="identity"))]
    batch = handler.run(reqs)
    alone = [handler.run([r])[0] for r in reqs]
    for b, a in zip(batch, alone, strict=True):
        np.testing.assert_allclose(b.actions, a.actions, rtol=0, atol=TOL)
        np.testing.assert_allclose(b.sparse_actions, a.sparse_actions, rtol=0, atol=TOL)
    # the guided rows did move toward the previous chunk's rows
    plain = handler.run([_request(debug_policy, 1)])[0]
    assert np.abs(batch[1].actions[:4] - prev[:4]).max() < np.abs(plain.actions[:4] - prev[:4]).max() / 10
    # plain rows batched together are the plain call's, bit for bit, whatever guided rows came with them
    plain_pair = handler.run([reqs[0], reqs[2]])
    assert np.array_equal(plain_pair[0].actions, batch[0].actions)
    assert np.array_equal(plain_pair[1].actions, batch[2].actions)
    assert {handler.batch_key(r) for r in reqs} == {"batch", "guided"}


def test_execution_dof_is_checked_on_the_hop(debug_policy):
    with pytest.raises(ValidationFailure, match=r"execution\.remaining_actions: expected float array of shape "
                                                r"\(n, 14\) for aloha"):
        _request(debug_policy, 0, ExecutionState(remaining_actions=np.zeros((5, 7), np.float32), delay_steps=1))
    req = _request(debug_policy, 0, ExecutionState(remaining_actions=np.zeros((5, 14), np.float32), delay_steps=1))
    assert IdmRequest.unpackb(req.packb()) == req
    assert "execution" not in _request(debug_policy, 0).to_wire()  # a plain request is what it was before
