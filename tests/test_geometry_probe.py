"""benchmarks/geometry_probe.py on a real one-step run: the true geometry explains the frames best."""
import json
import re
import subprocess
import sys
from pathlib import Path

import torch

from monopcc.data.dataset import BagTripletDataset
from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.training.trainer import TrainConfig, train

REPO = Path(__file__).resolve().parents[1]


def test_probe_ranks_the_truth_first_and_reports_the_true_motion(tmp_path):
    torch.set_num_threads(1)
    bag = write_synthetic_bag(tmp_path / "bag", SyntheticConfig(width=64, height=64, frames=8, seed=4, speed=0.08))
    (tmp_path / "data.yaml").write_text(json.dumps({"train": [str(bag)]}))
    config = TrainConfig(height=64, width=64, batch_size=2, depth_net_kwargs={"width": 8},
                         pose_net_kwargs={"width": 8}, warmup_steps=1, followup_steps=0, checkpoint_every=1,
                         progress=False)
    dataset = BagTripletDataset([bag], height=64, width=64)
    train(config, dataset, tmp_path / "run", K_normalised=dataset.bags[0].K_normalised[0])
    run = subprocess.run([sys.executable, "-m", "benchmarks.geometry_probe", str(tmp_path / "run"), "1",
                          "--data", str(tmp_path / "data.yaml"), "--triplets", "4"],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    terms = {m[1].strip(): float(m[2]) for m in re.finditer(r"^([a-z ,]+?)\s+(\d\.\d{5})$", run.stdout, re.M)}
    assert set(terms) == {"truth", "constant depth, true motion", "networks", "their depth, true motion",
                          "their translation, true rotation", "their rotation, true translation"}
    # a one-step network is nearly flat and nearly still: the true motion must explain the frames better
    assert terms["truth"] < terms["constant depth, true motion"] < terms["networks"]
    assert terms["their depth, true motion"] < terms["networks"]
    predicted, true = map(float, re.search(r"predicted / true \(deg\)\s+([\d.]+)/([\d.]+)", run.stdout).groups())
    assert predicted < true and true > 0.05
