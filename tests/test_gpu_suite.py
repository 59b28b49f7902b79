"""benchmarks/gpu_suite.py runs end to end on the CPU (--device cpu --smoke: the lite nets at a tiny size),
as a user runs it, and writes its JSON and table."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_gpu_suite_smoke_on_cpu(tmp_path):
    run = subprocess.run([sys.executable, "-m", "benchmarks.gpu_suite", "--device", "cpu", "--smoke", "--out", str(tmp_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    report = json.loads((tmp_path / "gpu_suite.json").read_text())
    engine = [r for r in report["engine"] if "error" not in r]
    assert {r["net"] for r in engine} == {"lite"} and all(r["frame"]["median_ms"] > 0 for r in engine)
    baselines = [r for r in engine if r["mode"] == "fp32"]
    assert len(baselines) == 1 and baselines[0]["depth_speedup"] == 1.0 and len(engine) == 2
    assert all(r["abs_rel_vs_fp32"] <= 0.01 for r in engine)
    assert report["node"] and all(r["depth_hz"] > 0 for r in report["node"])
    assert {r["phase"] for r in report["training"]} == {"warmup", "followup"}
    assert all(r["images_per_s"] > 0 for r in report["training"])
    table = (tmp_path / "gpu_suite.md").read_text()
    assert table.count("\n| lite |") == len(report["engine"]) + len(report["node"]) + len(report["training"])
    assert "gpu_suite.json" in run.stdout
