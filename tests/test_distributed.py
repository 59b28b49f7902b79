"""torchrun with 2 CPU processes (gloo): the gradient is exactly the mean of the per-process gradients, and
the run tracks one process with the same global batch and seed.

On CPU BatchNorm statistics are per process (SyncBatchNorm needs a GPU), so a 2×1 run normalises over one
image per layer where a 1×2 run uses two: their losses agree within 5 %, not bit for bit. Data split,
gradient averaging, learning rates and EMA are otherwise the same computation.
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torch.utils.data import default_collate

from monopcc.data.dataset import BagTripletDataset
from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.training.checkpoint import checkpoint_path, latest_checkpoint, load_checkpoint
from monopcc.training.trainer import WARMUP, ResumableSampler, SeededItems, build_nets, build_optimizer
from monopcc.training.config import TrainConfig
from random_model import NARROW_NETS

REPO = Path(__file__).resolve().parents[1]
SETTINGS = ["--height", "64", "--width", "64", "--warmup-steps", "2", "--followup-steps", "1", "--epoch-steps", "1",
            "--ema-every", "1", "--log-every", "1", "--checkpoint-every", "1", "--keep-checkpoints", "0",
            "--validate-every", "0", "--no-progress", "--threads", "1",
            "--depth-net-kwargs", json.dumps(NARROW_NETS["depth_net_kwargs"]),
            "--pose-net-kwargs", json.dumps(NARROW_NETS["pose_net_kwargs"])]


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return write_synthetic_bag(tmp_path_factory.mktemp("bag") / "ddp",
                               SyntheticConfig(width=64, height=64, frames=8, seed=4, speed=0.05))


def _losses(run_dir):
    rows = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    return [r["loss"] for r in rows if r["phase"] in ("warmup", "followup")]


def _reference_gradient(bag):
    """What DDP must compute at step 1: the mean over ranks of each rank's own batch-1 gradient (same seed,
    same first items of the split permutation, same seeded augmentation)."""
    torch.manual_seed(0)  # as monopcc-train seeds before building the networks
    config = TrainConfig(height=64, width=64, batch_size=1, **NARROW_NETS)
    nets = build_nets(config)
    items = SeededItems(BagTripletDataset([bag], height=64, width=64, augment=True), seed=0)
    gradients, losses = [], []
    for rank in range(2):
        sampler = ResumableSampler(items, 2, rank, seed=0)
        sampler.set_position(0, 0)
        batch = default_collate([items[next(iter(sampler))]])
        nets.zero_grad()
        loss = nets.train()(batch, WARMUP)["loss"]
        loss.backward()
        losses.append(float(loss))
        gradients.append([p.grad.clone() for group in build_optimizer(nets, config).param_groups
                          for p in group["params"]])
    return [(a + b) / 2 for a, b in zip(*gradients)], sum(losses) / 2


def test_two_gloo_processes_average_gradients_and_track_one_process(bag, tmp_path):
    single, ddp = tmp_path / "single", tmp_path / "ddp"
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           "training/train.py", str(bag), "--run-dir", str(ddp), "--batch-size", "1", *SETTINGS],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    resolved = json.loads((ddp / "config.json").read_text())["resolved"]
    assert resolved["world_size"] == 2 and resolved["global_batch_size"] == 2

    # Step 1 exactly: AdamW's first moment after one step is (1 − β1)·g, g the all-reduced gradient.
    first = load_checkpoint(checkpoint_path(ddp, 1))
    expected, expected_loss = _reference_gradient(bag)
    state = first["optimizer"]["state"]
    assert len(state) == len(expected)
    for index, gradient in enumerate(expected):
        torch.testing.assert_close(state[index]["exp_avg"] / 0.1, gradient, rtol=1e-3, atol=1e-6)
    assert _losses(ddp)[0] == pytest.approx(expected_loss, rel=1e-5)

    # The whole run against one process with batch 2: per-process BatchNorm is the only difference.
    done = subprocess.run([sys.executable, "-m", "training.train", str(bag), "--run-dir", str(single),
                           "--batch-size", "2", *SETTINGS], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert _losses(ddp) == pytest.approx(_losses(single), rel=0.05)
    final = load_checkpoint(latest_checkpoint(ddp))
    assert final["step"] == 3 and final["ema"] is not None
