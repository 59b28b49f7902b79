"""Adaptation to a recording without truth: the two-view validation, early stopping and the time limit of the
training loop, and `monopcc-adapt` on the sample bag as docs/training.md gives it."""
import dataclasses
import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from monopcc.data.dataset import BagTripletDataset
from monopcc.data.two_view import TwoViewSettings
from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.inference.model_file import load_model
from monopcc.training.checkpoint import checkpoint_path, load_checkpoint
from monopcc.training.config import TrainConfig
from monopcc.method.steps import LossConfig
from monopcc.training.trainer import EarlyStop, build_nets, train, two_view_validation
from readme import readme_commands

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 64
ADAPT_LINE = shlex.split(readme_commands("monopcc-adapt ")[0], comments=True)


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    return write_synthetic_bag(tmp_path_factory.mktemp("bag") / "tiny",
                               SyntheticConfig(width=W, height=H, frames=10, seed=5, speed=0.05))


def _config(**changes) -> TrainConfig:
    loss = LossConfig(motion="flow", automask=False, flow_fallback="posenet")
    return TrainConfig(**{**dict(height=H, width=W, batch_size=2, log_every=1, epoch_steps=3, progress=False,
                                 depth_net_kwargs={"width": 8}, pose_net_kwargs={"width": 8}, warmup_steps=6,
                                 followup_steps=0, validate_frames=4, validation="two_view", loss=loss,
                                 checkpoint_every=100), **changes})


@pytest.fixture(scope="module")
def datasets(tiny_bag, tmp_path_factory):
    """(training, validation) items of the tiny bag with the flow's two-view motion."""
    two_view = dict(height=H, width=W, two_view=TwoViewSettings(), two_view_cache=tmp_path_factory.mktemp("cache"),
                    progress=False)
    return BagTripletDataset([tiny_bag], augment=True, **two_view), BagTripletDataset([tiny_bag], **two_view)


def test_early_stop_counts_validations_since_the_best_and_carries_its_state():
    early = EarlyStop(patience=2)
    assert early.update(10, 0.5) is None and early.update(20, 0.4) is None
    assert early.update(30, 0.45) is None and early.best_step == 20
    resumed = EarlyStop.from_state(early.state(), patience=2)
    assert "2 validations without a better score than step 20" in resumed.update(40, float("nan"))
    assert EarlyStop(patience=0).update(1, 1.0) is None and EarlyStop(patience=0).update(2, 2.0) is None


def test_two_view_validation_scores_the_depth_against_the_recording_s_own_geometry(tmp_path, monkeypatch):
    """On the sample bag's flow (no truth read): the bundled model's depth is closer to the triangulated points than
    an untrained network's (near a constant depth; the exact depth scores 0.102, the points' own noise), and the
    networks' mode is left as it was; validation items without two-view motion are a clear error."""
    from monopcc.data.spec import BagSource, build_dataset
    from monopcc.training.adapt import AdaptSettings, adapt_config
    from monopcc.training.init_weights import init_from

    monkeypatch.setenv("MONOPCC_CACHE_DIR", str(tmp_path))
    model = REPO / "models" / "monopcc_efficientnet_synthetic.pt"
    config = dataclasses.replace(adapt_config(model, AdaptSettings()), validate_frames=32)
    items = build_dataset([BagSource(str(REPO / "bags" / "synthetic_colon"))], config, augment=False, motion="flow")
    untrained, trained = build_nets(config), build_nets(config)
    init_from(trained.depth, trained.pose, model)
    trained.train()
    good, bad = two_view_validation(trained, items, config), two_view_validation(untrained, items, config)
    assert trained.training and good["frames"] == 32 and 0 < good["score"] < 0.92 * bad["score"], (good, bad)
    plain = BagTripletDataset([REPO / "bags" / "synthetic_colon"], height=config.height, width=config.width)
    with pytest.raises(ValueError, match="two-view motion"):
        two_view_validation(trained, plain, config)


def test_early_stopping_exports_the_best_validation_s_networks(datasets, tmp_path):
    """At a rate that wrecks the networks, the two-view validation stops improving at once: training stops after
    `early_stop_patience` validations, keeps the best's checkpoint and exports its networks."""
    torch.manual_seed(0)
    config = _config(lr_depth_encoder=0.5, lr_rest=0.5, lr_pose=0.5, validate_every=1, early_stop_patience=2,
                     keep_checkpoints=1)
    train_set, val_set = datasets
    result = train(config, train_set, tmp_path, K_normalised=val_set.bags[0].K_normalised[0], val_set=val_set)
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    scores = {r["step"]: r["val_score"] for r in rows if r["phase"] == "validation"}
    assert result.stopped and "validations without a better score" in result.stopped and result.step < 6
    assert result.best_step == min(scores, key=scores.get) and result.best_score == scores[result.best_step]
    best = load_checkpoint(checkpoint_path(tmp_path, result.best_step))["nets"]
    exported = load_model(result.model_path).depth_net.state_dict()
    assert all(torch.equal(exported[k], best["depth." + k].to(exported[k].dtype)) for k in exported)
    assert [r for r in rows if r["phase"] == "stopped"][0]["best_step"] == result.best_step


def test_the_time_limit_stops_training_and_exports(tiny_bag, tmp_path):
    posed = dict(height=H, width=W, pose_topic="/ground_truth/odom", require_poses=True)
    train_set = BagTripletDataset([tiny_bag], augment=True, **posed)
    K = train_set.bags[0].K_normalised[0]
    odometry = _config(loss=LossConfig(motion="odometry", odometry_scale=0.05, automask=False), validation="depth")
    result = train(odometry, train_set, tmp_path, K_normalised=K, time_limit_s=1e-6, metric_scale=0.123)
    assert result.step == 1 and "time limit" in result.stopped and result.interrupted is None
    assert load_model(result.model_path).metric_scale == 0.05  # the odometry's, over the fallback
    fallback = train(dataclasses.replace(odometry, loss=LossConfig(automask=False)), train_set, tmp_path / "posenet",
                     K_normalised=K, time_limit_s=1e-6, metric_scale=0.123)
    assert load_model(fallback.model_path).metric_scale == 0.123


def test_monopcc_adapt_on_the_sample_bag_as_the_guide_gives_it(tmp_path, monkeypatch):
    """docs/training.md's command (its output in a temporary folder, two steps): the flow's motion, a held-out
    two-view score before and after, the adapted model beside the run's folder, with the starting model's
    networks, input and scale; a recording that is not there is a clear error."""
    monkeypatch.setenv("MONOPCC_CACHE_DIR", str(tmp_path / "cache"))
    assert ADAPT_LINE[:2] == ["monopcc-adapt", "bags/synthetic_colon"] and "--out" in ADAPT_LINE
    out = tmp_path / "adapted.pt"
    line = ADAPT_LINE[1:]
    line[line.index("--out") + 1] = str(out)
    done = subprocess.run([sys.executable, "-m", "training.adapt", *line, "--max-steps", "2", "--validate-every", "1",
                           "--threads", "2", "--no-progress"], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    assert "trained 2 steps" in done.stdout and "held-out two-view error" in done.stdout, done.stdout
    start = load_model(REPO / "models" / "monopcc_efficientnet_synthetic.pt")
    adapted = load_model(out)
    assert (adapted.input_height, adapted.input_width, adapted.metric_scale) == \
        (start.input_height, start.input_width, start.metric_scale)
    assert adapted.provenance["motion"] == "flow"
    runs = list(tmp_path.glob("adapted_run_*"))
    assert len(runs) == 1
    config = json.loads((runs[0] / "config.json").read_text())
    assert config["train"]["validation"] == "two_view" and config["motion_pairs"]["usable"] > 0
    rows = [json.loads(line) for line in (runs[0] / "log.jsonl").read_text().splitlines()]
    assert len([r for r in rows if r["phase"] == "validation"]) == 2

    missing = subprocess.run([sys.executable, "-m", "training.adapt", str(tmp_path / "nothing"), "--out",
                              str(tmp_path / "x.pt")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert missing.returncode == 2 and "nothing" in missing.stderr and "Traceback" not in missing.stderr
