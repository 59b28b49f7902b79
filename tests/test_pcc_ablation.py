"""The PCC ablation end to end at toy size: every arm branches from one warm-up with its own settings."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag

REPO = Path(__file__).resolve().parents[1]


def ablation(argv: list[str]) -> subprocess.CompletedProcess:
    """benchmarks/pcc_ablation.py run as a user runs it."""
    return subprocess.run([sys.executable, "-m", "benchmarks.pcc_ablation", *argv], cwd=REPO, capture_output=True,
                          text=True, timeout=900)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablation_bags")
    paths = {name: write_synthetic_bag(root / name, SyntheticConfig(width=64, height=64, frames=6, seed=seed,
                                                                     speed=0.05), compressed=True)
             for name, seed in (("train", 1), ("val", 2), ("test", 3))}
    (root / "data.yaml").write_text(json.dumps({"train": [str(paths["train"])], "val": [str(paths["val"])]}))
    return root


def test_arms_branch_from_one_warmup_and_are_compared_with_the_baseline(bags, tmp_path):
    out = tmp_path / "ablation"
    argv = ["--data", str(bags / "data.yaml"), "--test", str(bags / "test"), "--out", str(out),
            "--seeds", "0", "1", "--warmup-steps", "2", "--followup-steps", "2", "--epoch-steps", "1",
            "--ema-every", "1", "--validate-every", "1", "--validate-frames", "2", "--height", "64", "--width", "64",
            "--batch-size", "2", "--depth-net", "lite", "--depth-net-kwargs", '{"width": 8}',
            "--pose-net-kwargs", '{"width": 8}', "--corruptions", "brightness", "--frame-step", "1",
            "--arms", "abt", "release", "release_pcp", "--threads", "1", "--no-bf16"]
    run = ablation(argv)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((out / "ablation.json").read_text())
    assert list(report["arms"]) == ["baseline", "abt", "release", "release_pcp"]
    assert report["arms"]["release"]["test_vs_baseline"]["n"] == 2 * 6  # both seeds' test frames, pooled
    assert set(report["arms"]["abt"]["corrupted"]) == {f"brightness{s}" for s in range(1, 6)}
    config = {arm: json.loads((out / f"{arm}_seed0" / "config.json").read_text())["train"]
              for arm in ("baseline", "abt", "release", "release_pcp")}
    assert not config["baseline"]["loss"]["cycle"] and not config["abt"]["loss"]["cycle"]
    assert config["abt"]["loss"]["abt"] and not config["baseline"]["loss"]["abt"]
    assert config["release"]["recipe"] == "release" and config["release"]["ema_refresh"] == "validation"
    assert config["release"]["loss"]["source_reduction"] == "mean" and config["release"]["loss"]["pcp_weight"] == 0
    assert config["release_pcp"]["loss"]["pcp_features"] == "imagenet"
    assert config["release_pcp"]["loss"]["pcp_weight"] == 1e-3
    assert all(c["warmup_steps"] == 0 and c["followup_steps"] == 2 for c in config.values())
    # every arm of a seed starts from that seed's warm-up, and the objectives change the weights
    def weights(run):
        return torch.load(run / "model.pt", weights_only=True)["depth_state_dict"]
    warm, base, release = (weights(out / name) for name in ("warmup_seed0", "baseline_seed0", "release_seed0"))
    assert any(not torch.equal(base[k], warm[k]) for k in warm)
    assert any(not torch.equal(base[k], release[k]) for k in base)
    assert "| release |" in (out / "ablation.md").read_text()


def test_unknown_arm_is_refused(bags):
    run = ablation(["--data", str(bags / "data.yaml"), "--test", str(bags / "test"), "--arms", "no_everything"])
    assert run.returncode == 2 and "unknown arm 'no_everything'" in run.stderr


def test_known_motion_reaches_every_arm():
    from benchmarks.pcc_ablation import ARMS, arm_config, build_parser
    args = build_parser().parse_args(["--data", "d.yaml", "--test", "t", "--motion", "odometry",
                                      "--odometry-scale", "0.23"])
    configs = [arm_config(arm, args) for arm in ARMS]
    assert all(c.loss.motion == "odometry" and c.loss.odometry_scale == 0.23 for c in configs)
    assert arm_config("release", build_parser().parse_args(["--data", "d", "--test", "t"])).loss.motion == "posenet"
    rates = {arm: arm_config(arm, args).lr_followup for arm in ("paper", "release", "release_paper_rate")}
    assert rates == {"paper": 5e-5, "release": 2e-5, "release_paper_rate": 5e-5}


def test_the_shading_loss_and_the_depth_range_reach_every_arm():
    from benchmarks.pcc_ablation import ARMS, arm_config, build_parser
    args = build_parser().parse_args(["--data", "d.yaml", "--test", "t", "--shading-weight", "0.05", "--min-depth",
                                      "0.004355", "--max-depth", "1.3066"])
    configs = [arm_config(arm, args) for arm in ARMS]
    assert all((c.loss.shading_weight, c.loss.min_depth, c.loss.max_depth) == (0.05, 0.004355, 1.3066) for c in configs)
    assert arm_config("paper", build_parser().parse_args(["--data", "d", "--test", "t"])).loss.shading_weight == 0.0
