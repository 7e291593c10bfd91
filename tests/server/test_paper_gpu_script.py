"""benchmarks/paper_gpu.py is meant for a GPU a later session may be lent: its smoke run on CPU
(the debug preset, the eager runtime) keeps it from rotting until then."""

from __future__ import annotations

import json

import pytest

from benchmarks import paper_gpu


def test_paper_gpu_script_smoke_run_on_cpu(tmp_path):
    out = tmp_path / "paper_gpu.json"
    assert paper_gpu.main(["--preset", "debug", "--device", "cpu", "--repeats", "2", "--runtime", "default,eager",
                           "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["device"] == "cpu" and report["dtype"] == "bf16" and set(report["runtimes"]) == {"default", "eager"}
    for row in report["runtimes"].values():
        stages = row["stages"]
        assert set(stages) == set(paper_gpu.STAGES) and all(stages[k]["p50"] > 0 for k in stages)
    assert report["runtimes"]["default"]["speedup"] == 1.0 and not report["unavailable"]


def test_paper_gpu_script_says_when_there_is_no_gpu(monkeypatch):
    monkeypatch.setattr(paper_gpu.torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit, match="no CUDA device"):
        paper_gpu.main(["--device", "cuda"])
