"""benchmarks/gpu_suite.py runs end to end on the CPU (--device cpu --smoke) and writes its JSON and table."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def test_gpu_suite_smoke_on_cpu(tmp_path):
    from gpu_suite import NETS, main
    assert main(["--device", "cpu", "--smoke", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "gpu_suite.json").read_text())
    engine = [r for r in report["engine"] if "error" not in r]
    assert {r["net"] for r in engine} == set(NETS) and all(r["frame"]["median_ms"] > 0 for r in engine)
    baselines = [r for r in engine if r["mode"] == "fp32"]
    assert len(baselines) == len(NETS) and all(r["depth_speedup"] == 1.0 for r in baselines)
    assert all(r["abs_rel_vs_fp32"] <= 0.01 for r in engine)
    assert report["node"] and all(r["depth_hz"] > 0 for r in report["node"])
    assert {r["phase"] for r in report["training"]} == {"warmup", "followup"}
    assert all(r["images_per_s"] > 0 for r in report["training"])
    table = (tmp_path / "gpu_suite.md").read_text()
    assert table.count("\n| lite |") == len([r for r in report["engine"] if r["net"] == "lite"]) + \
        len(report["node"]) + len(report["training"])
