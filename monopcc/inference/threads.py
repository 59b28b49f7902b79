"""How the inference threads share a few cores with the rest of their process and with other processes.

torch's intra-op pool is OpenMP's (libgomp). When a parallel region ends, its workers by default spin for a
while before they sleep; OpenVINO's and onnxruntime's pools do the same. On two cores, a pool that spins
while another runtime, the ROS executor or the bag player has work takes that core from them: measured in
benchmarks/probes/threads.py and benchmarks/RESULTS.md ("Issue 27"). OpenMP reads its wait policy once, when torch
first loads it, so `wait_passively` must run before the first `import torch` of a process.
"""
from __future__ import annotations

import os
import sys

WAIT_SETTINGS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")  # the user's own choice, if either is set


def wait_passively() -> bool:
    """Set OMP_WAIT_POLICY=PASSIVE (idle workers sleep at once) unless the environment already chooses a wait
    policy or torch is already loaded; True when the policy is passive."""
    if not any(name in os.environ for name in WAIT_SETTINGS) and "torch" not in sys.modules:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE" and "GOMP_SPINCOUNT" not in os.environ
