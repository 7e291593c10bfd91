"""recipes.latent_skew: a lossless recording's first frame is the fresh render (infinite PSNR, zero
skew); the H.264 one is not (finite PSNR, a skew above zero and below the motion that follows)."""

from __future__ import annotations

import math

import pytest

from geact_server.data.source import open_source
from geact_server.policy import Policy
from recipes import latent_skew
from robot_client.control.record import record


@pytest.mark.slow  # records two expert episodes (~15 s on 2 cores): make test stays under CI's 15 min
def test_lossless_has_no_skew_and_h264_has_some(tmp_path, capsys):
    policy = Policy.from_preset("debug").eval()
    rows = {}
    for lossless in (True, False):
        out = tmp_path / ("lossless" if lossless else "h264")
        info = record("pick-red-cube-left", 1, out, seed=1_000_000, lossless=lossless)
        rows[lossless] = latent_skew.episode_rows(policy, open_source(out, "aloha"), "pick-red-cube-left", 0,
                                                  info["episodes"][0]["seed"])
    for r in rows[True]:
        assert math.isinf(r["psnr"]) and r["skew"] < 1e-4, r
    for r in rows[False]:
        assert 30 < r["psnr"] < math.inf and 0 < r["skew"], r
    assert any(r["skew"] < r["motion"] for r in rows[False])
    ckpt = policy.save(tmp_path / "ckpt")  # the command: seeds from the recording's meta/recording.json
    assert latent_skew.main(["--checkpoint", str(ckpt), "--data", str(tmp_path / "h264"), "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "| 0 | top |" in out and "right_wrist: skew / motion median" in out
