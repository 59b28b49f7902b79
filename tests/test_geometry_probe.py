"""benchmarks/geometry_probe.py and pose_fit.py on a real bag and a real one-step run."""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from monopcc.data.dataset import BagTripletDataset
from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.training.trainer import TrainConfig, train

REPO = Path(__file__).resolve().parents[1]


def benchmark(name: str, *argv: str) -> subprocess.CompletedProcess:
    run = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *argv], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    return run


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    bag = write_synthetic_bag(root / "bag", SyntheticConfig(width=64, height=64, frames=8, seed=4, speed=0.08))
    (root / "data.yaml").write_text(json.dumps({"train": [str(bag)]}))
    return root


def test_probe_ranks_the_truth_first_and_reports_the_true_motion(data, tmp_path):
    torch.set_num_threads(1)
    config = TrainConfig(height=64, width=64, batch_size=2, depth_net_kwargs={"width": 8},
                         pose_net_kwargs={"width": 8}, warmup_steps=1, followup_steps=0, checkpoint_every=1,
                         progress=False)
    dataset = BagTripletDataset([data / "bag"], height=64, width=64)
    train(config, dataset, tmp_path / "run", K_normalised=dataset.bags[0].K_normalised[0])
    run = benchmark("geometry_probe", str(tmp_path / "run"), "1", "--data", str(data / "data.yaml"), "--triplets", "4")
    terms = {m[1].strip(): float(m[2]) for m in re.finditer(r"^([a-z ,]+?)\s+(\d\.\d{5})$", run.stdout, re.M)}
    assert set(terms) == {"truth", "constant depth, true motion", "networks", "their depth, true motion",
                          "their translation, true rotation", "their rotation, true translation"}
    # a one-step network is nearly flat and nearly still: the true motion must explain the frames better
    assert terms["truth"] < terms["constant depth, true motion"] < terms["networks"]
    assert terms["their depth, true motion"] < terms["networks"]
    predicted, true = map(float, re.search(r"predicted / true \(deg\)\s+([\d.]+)/([\d.]+)", run.stdout).groups())
    assert predicted < true and true > 0.05


def test_pose_fit_trains_a_posenet_on_the_true_depth(data):
    run = benchmark("pose_fit", "--data", str(data / "data.yaml"), "--lr", "1e-3", "--steps", "6", "--every", "3",
                    "--height", "64", "--width", "64", "--batch-size", "2", "--pose-net-kwargs", '{"width": 8}',
                    "--triplets", "4")
    rows = [json.loads(line) for line in run.stderr.splitlines() if line.startswith("{")]
    assert [r["step"] for r in rows] == [3, 6]
    assert all(r["true_rotation_deg"] > 0.05 and len(r["axis_correlation"]) == 3 for r in rows)
    # the weights move: the predicted rotation differs between the two reports
    assert rows[0]["rotation_deg"] != rows[1]["rotation_deg"]
