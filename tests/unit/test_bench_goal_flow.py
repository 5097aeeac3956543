"""The goal-flow benchmark runs and writes the documented JSON (no timing assertions)."""

from __future__ import annotations

import json

import torch

from bench.goal_flow import main


def test_bench_writes_report(tmp_path) -> None:
    out = tmp_path / "goal_flow.json"
    threads = torch.get_num_threads()
    assert main(["--json", str(out), "--num-goals", "8", "--repeats", "3", "--warmup", "1"]) == 0
    assert torch.get_num_threads() == threads  # restored
    report = json.loads(out.read_text())
    for key in ("p50_ms", "p99_ms", "K", "flow", "threads", "torch", "model"):
        assert key in report
    assert report["K"] == 8 and report["flow"] == "maf" and report["threads"] == 1
    assert 0 < report["p50_ms"] <= report["p99_ms"]
    assert report["torch"] == torch.__version__ and "untrained" in report["model"]
