"""benchmarks/probes/concurrency.py at a tiny size, as a user runs it."""
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_both_schedules_run_for_both_networks():
    run = subprocess.run([sys.executable, "-m", "benchmarks.probes.concurrency", "--sizes", "64x64", "--threads", "2", "1",
                          "--repeats", "2"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    rows = re.findall(r"^  (sequential|two threads)\s+threads (\d)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)×$", run.stdout, re.M)
    assert [(r[0], r[1]) for r in rows] == [("sequential", "2"), ("two threads", "2"),
                                            ("sequential", "1"), ("two threads", "1")] * 2
    assert all(float(r[2]) > 0 for r in rows)
    assert [float(r[4]) for r in rows][::4] == [1.0, 1.0]  # each network's first row is its reference
    assert "efficientnet_lite0 DepthNet" in run.stdout and "lite (random) DepthNet" in run.stdout
