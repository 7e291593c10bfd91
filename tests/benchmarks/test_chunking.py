"""`python -m benchmarks.chunking` smoke run: the debug preset (random weights), one pick episode cut
at 40 steps, D in {0, 3}, every execution mode, model and expert; plus its two metrics on known inputs.
The numbers of a random-weight model mean nothing: this checks that the matrix runs and reports."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.chunking.cli import main
from benchmarks.chunking.metrics import arm_joints, mean_jerk, switch_steps


def test_metrics_on_known_commands():
    a = np.zeros((10, 14))
    a[5:, 0] = 0.3  # a 0.3 rad step at t = 5 on the left waist
    a[:, 6] = np.arange(10)  # the left gripper ramps: never counted
    joints = arm_joints()
    assert 6 not in joints and 13 not in joints and len(joints) == 12
    assert switch_steps(a, [5, 8, 0, 99], joints) == [0.3, 0.0]  # step 0 and steps past the end are no switch
    ramp = np.tile(np.arange(10.0)[:, None] ** 3, (1, 14))  # t^3: third difference 6 everywhere
    assert mean_jerk(ramp, 0.5, joints) == 6 / 0.5**3 and mean_jerk(a[:3], 0.1, joints) == 0.0


@pytest.mark.slow  # 40 episodes of 40 steps, model and expert (~20 s): make test keeps its margin under 15 min
def test_smoke_run_writes_the_table_and_plot(tmp_path, capsys):
    out = tmp_path / "chunking"
    rc = main(["--episodes", "1", "--delays", "0,3", "--task", "pick-red-cube-left", "--max-steps", "40",
               "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    cells = {(c["policy"], c["execution"], c["delay"]) for c in doc["cells"]}
    modes = {"model": ("sync", "async", "blend", "rtc-identity", "rtc-vjp"),
             "expert": ("sync", "async", "blend", "rtc")}
    assert cells == {(p, e, d) for p, es in modes.items() for e in es for d in (0, 3)}
    for c in doc["cells"]:
        assert c["episodes"] == 1 and c["calls"] >= 2 and not c["errors"], c
        assert (c["idm_ms"] is None) == (c["policy"] == "expert")
    assert set(doc["idm_ratios"]) == {"identity", "vjp"} and min(doc["idm_ratios"].values()) > 0
    table = (out / "table.md").read_text()
    assert "| model | rtc-vjp | 3 | 1 |" in table and table in capsys.readouterr().out
    assert (out / "chunking.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["--executions", "sync,fast", "--out", str(out)]) == 2
    assert main(["--rtc-jacobian", "exact", "--out", str(out)]) == 2
