"""`python -m benchmarks.latency` smoke run on the debug preset: every path is timed, every future's
fetch ends decoded or superseded (none left waiting), the stack was idle beside the in-process path,
and the JSON holds what docs/serving.md reads. The figures of random weights mean nothing here."""

from __future__ import annotations

import json

import pytest

from benchmarks.latency import main


@pytest.mark.slow  # starts a whole `geact serve` stack (~20-40 s on 2 cores)
def test_smoke_run_times_every_path(tmp_path, capsys):
    out = tmp_path / "latency.json"
    assert main(["--preset", "debug", "--calls", "4", "--block", "2", "--robots", "2", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["paths"]) == {"in process, before the stack started", "in process", "POST /act", "Zenoh",
                                 "POST /act + future"}
    assert all(row["n"] == 4 and row["p50_ms"] > 0 for row in doc["paths"].values())
    assert doc["paths"]["in process"]["stack_cores"] < 0.5  # nothing left running in the stack between blocks
    fut = doc["futures"]
    assert fut["decoded"] + fut["superseded"] == 4 + 3 and fut["decoded"] >= 1  # timed + warm-up calls
    assert doc["first_ms"] > 0 and doc["ready_s"] > 0 and doc["first_timing_ms"]["total"] > 0
    assert {"idm", "encode.queue", "plan.hop"} <= set(doc["parts"]["POST /act"])
    assert set(doc["ratios"]) >= {"POST /act / in process", "futures on / off (POST /act)"}
    assert "POST /act / in process" in capsys.readouterr().out
