"""The benchmarks of benchmarks/ run as a user runs them (`python -m`), at toy size, on the sample bag and the
bundled model; what needs hardware this machine may lack (a GPU, several processes' worth of cores) runs its
CPU path. inference, gpu_suite and pcc_ablation have tests of their own; the probes of benchmarks/probes/ are
tested in tests/test_probes_run.py."""
import json
import math
import re
import shlex
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from monopcc.inference.model_file import load_model
from readme import readme_commands

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "monopcc_efficientnet_synthetic.pt"


def benchmark(name: str, *argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    run = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *argv], cwd=REPO, capture_output=True,
                         text=True, timeout=timeout)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    return run


def pairs(cells: list[str]) -> list[tuple[float, float]]:
    """'median/p95' cells as number pairs."""
    return [tuple(float(v) for v in cell.split("/")) for cell in cells]


def test_node_latency_feeds_depth_node_a_live_stream(ros_domain):
    """Without scale_topic and with it (the sample bag's poses beside its frames): the node's rates and
    latencies, and a scale it measured."""
    run = benchmark("node_latency", "--model", str(MODEL), "--input-size", "64x64", "--rates", "10",
                    "--seconds", "2", "--scale", "off,triangulation")
    rows = [line.split() for line in run.stdout.splitlines() if re.match(r"^\s*(off|triangulation) +10 ", line)]
    assert [row[0] for row in rows] == ["off", "triangulation"], run.stdout
    for scale, rate, depth_hz, odom_hz, dropped_of_in, *cells in rows:
        dropped, received = map(int, dropped_of_in.split("/"))
        assert 0 < float(depth_hz) <= 12 and 0 < float(odom_hz) <= 12 and 0 <= dropped < received
        (receive, _), (stamp, _), _, (network, _), _ = latencies = pairs(cells)
        assert all(math.isfinite(v) for pair in latencies for v in pair)
        assert 0 < network <= receive <= stamp  # per frame: the forwards within receive→publish, within stamp→publish
    assert f"model {MODEL}, network input 64x64" in run.stdout
    assert re.search(r"triangulation at 10 Hz: estimated, [0-9.e+-]+ m per model unit", run.stdout), run.stdout


def test_soak_loops_the_sample_bag_and_reads_the_node_memory(ros_domain):
    run = benchmark("soak", "--model", str(MODEL), "--seconds", "2", "--interval", "1", "--rate", "10")
    rows = re.findall(r"^\s+(\d+)\s+(\d+)\s+(\d+)\s+([\d.]+)\s+(-?\d+)\s+([\d.]+|nan)/([\d.]+|nan)\s+([\d.]+)\s+[\d.]+$",
                      run.stdout, re.M)
    assert [int(r[0]) for r in rows] == [1, 2]
    sent, out = (sum(int(r[i]) for r in rows) for i in (1, 2))
    assert sent > 0 and all(float(r[7]) > 100 for r in rows)  # sent frames, the node's resident MiB
    assert f"total: sent {sent}, depth out {out} (" in run.stdout and f"no output {sent - out}" in run.stdout
    growth = float(re.search(r"growth after warm-up ([-+][\d.]+) %", run.stdout)[1])
    assert math.isfinite(growth) and re.search(r"^depth_node exited [\d.]+ s after SIGINT with status 0$", run.stdout,
                                               re.M)


def test_train_throughput_times_both_phases():
    run = benchmark("train_throughput", "--sizes", "64x64", "--batch-size", "2", "--warmup", "0", "--repeats", "1",
                    "--threads", "1")
    rows = re.findall(r"^\| 64x64 \| (warmup|followup) \| ([\d.]+) \| ([\d.]+) \| ", run.stdout, re.M)
    assert [phase for phase, *_ in rows] == ["warmup", "followup"]
    for _, seconds, images_per_s in rows:
        assert float(seconds) > 0 and float(images_per_s) == pytest.approx(2 / float(seconds), rel=0.01, abs=0.01)


def test_ddp_scaling_runs_torchrun_on_the_sample_bag():
    """One process (the two-process run on gloo is tests/test_distributed.py's)."""
    run = benchmark("ddp_scaling", "--procs", "1", "--steps", "2", "--skip", "1", "--height", "64", "--width", "64",
                    "--batch-size", "2", timeout=600)  # torchrun's start-up is slow on a loaded machine
    row = re.search(r"^\| 1 \| 2 \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|$", run.stdout, re.M)
    assert row and float(row[1]) > 0 and (row[2], row[3]) == ("1.00", "1.00")


def test_dataset_throughput_reads_the_sample_bag_in_three_storages():
    run = benchmark("dataset_throughput", "--workers", "1", "--epochs", "1")
    rates = re.findall(r"^(.+?)\s+→ (\d+×\d+), (default_collate|collate_triplets)\s*:\s+(\d+) frames/s \(\s*(\d+) "
                       r"triplets/s\), first batch ([\d.]+) s$", run.stdout, re.M)
    bags = ["jpeg CompressedImage, mcap zstd (sample bag)", "rgb8 Image, mcap", "rgb8 Image, sqlite3"]
    assert [(b, s, c) for b, s, c, *_ in rates] == [(b, s, c) for b in bags for s in ("128×160", "256×320")
                                                   for c in ("default_collate", "collate_triplets")]
    for *_, frames, triplets, first in rates:
        assert int(frames) > 0 and abs(int(frames) / 3 - int(triplets)) <= 1 and float(first) >= 0
    ratios = re.findall(r"collate_triplets / default_collate: ([\d.]+)×; one process: (\d+) frames per CPU second",
                        run.stdout)
    assert len(ratios) == 6 and all(float(r) > 0 and int(f) > 0 for r, f in ratios)


def test_monovit_speed_times_the_reference_weights_in_every_cpu_mode():
    run = benchmark("monovit_speed", "--height", "64", "--width", "64", "--threads", "1", "--warmup", "1",
                    "--repeats", "1", "--reference", "tests/reference/official_monopcc")
    rows = {m[0]: [float(v) for v in m[1:]] for m in re.findall(
        r"^(cpu [a-z0-9_ ]+?)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.e+-]+)\s+([\d.e+-]+)$", run.stdout, re.M)}
    assert {"cpu fp32 eager", "cpu fp32 channels_last", "cpu int8 dynamic linear"} <= set(rows)
    assert all(math.isfinite(v) and v >= 0 for values in rows.values() for v in values)
    median, _, fps, speed, difference, abs_rel = rows["cpu fp32 eager"]
    assert speed == 1.0 and difference == 0.0 and abs_rel == 0.0 and fps == pytest.approx(1e3 / median, rel=0.01, abs=0.06)
    assert rows["cpu fp32 channels_last"][4] < 1e-3  # the same arithmetic in another memory layout
    assert rows["cpu int8 dynamic linear"][5] > 0  # quantisation moves the depth
    assert re.search(r"-> fp32 eager here is [\d.]+x faster by median", run.stdout)


# official_import: a library of monovit_speed (--official-root), which needs a checkout of adam99goat/MonoPCC. The
# tests below give it a stand-in checkout whose networks/ import what the official mpvit.py imports.
MPVIT = '''import torch
from timm.data import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD
from timm.models.layers import DropPath, trunc_normal_
from einops import rearrange
from mmcv.runner import load_checkpoint
from mmcv.cnn import build_norm_layer
from mmseg.models.builder import BACKBONES
from mmseg.utils import get_root_logger


@BACKBONES.register_module()
class Block(torch.nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.norm = build_norm_layer(dict(type="BN"), channels)[1]
        self.drop_path = DropPath(0.1)

    def forward(self, x):
        height, width = x.shape[-2:]
        tokens = rearrange(x, "B (h Ch) H W -> B h (H W) Ch", h=2)
        return self.drop_path(self.norm(rearrange(tokens, "B h (H W) Ch -> B (h Ch) H W", H=height, W=width)))
'''


@pytest.fixture
def official_checkout(tmp_path):
    """A folder laid out as a MonoPCC checkout; the stand-in modules the import registers are removed after."""
    networks = tmp_path / "networks"
    networks.mkdir()
    (networks / "mpvit.py").write_text(MPVIT)
    (networks / "hr_layers.py").write_text("def upsample(x):\n    return x.repeat_interleave(2, -1).repeat_interleave(2, -2)\n")
    (networks / "hr_decoder.py").write_text("from .hr_layers import upsample\n")
    from benchmarks.official_import import PACKAGE
    yield tmp_path
    for name in [n for n in sys.modules if n.split(".")[0] in ("timm", "einops", "mmcv", "mmseg", PACKAGE)]:
        del sys.modules[name]


def test_official_import_loads_the_networks_with_stand_ins(official_checkout):
    from benchmarks.official_import import import_official_networks
    mpvit, hr_decoder = import_official_networks(official_checkout)
    block = mpvit.Block(6).eval()
    x = torch.rand(2, 6, 3, 4)
    assert isinstance(block.norm, torch.nn.BatchNorm2d)
    assert torch.equal(block(x), block.norm(x))  # the two rearranges undo each other; DropPath is the identity
    assert hr_decoder.upsample(x).shape == (2, 6, 6, 8)


def test_official_import_refuses_a_folder_that_is_not_a_checkout(tmp_path):
    from benchmarks.official_import import import_official_networks
    with pytest.raises(SystemExit, match="mpvit.py not found: --official-root must be a MonoPCC checkout"):
        import_official_networks(tmp_path)


def test_rearrange_regroups_named_axes_as_reshape_and_permute_do():
    from benchmarks.official_import import rearrange
    x = torch.rand(2, 6, 3, 4)
    tokens = rearrange(x, "B (h Ch) H W -> B h (H W) Ch", h=2)
    assert torch.equal(tokens, x.reshape(2, 2, 3, 3, 4).permute(0, 1, 3, 4, 2).reshape(2, 2, 12, 3))
    assert torch.equal(rearrange(tokens, "B h (H W) Ch -> B (h Ch) H W", H=3, W=4), x)
    with pytest.raises(ValueError, match="cannot infer"):
        rearrange(x, "B (h Ch) H W -> B h Ch H W")






def test_metric_scale_plays_the_bag_through_depth_node_with_and_without_scale_topic(ros_domain):
    run = benchmark("metric_scale", "--model", str(MODEL), "--rate", "0.25", "--from-frame", "60")
    labels = ("scale_topic, triangulation", "scale_topic, posenet", "stored scale")
    rows = {label: line[len(label):].split() for line in run.stdout.splitlines() for label in labels
            if line.startswith(label + " ")}
    assert set(rows) == set(labels), run.stdout
    for frames, metric, median_scaled, ratio, _, oracle in rows.values():
        # a toy run (a loaded machine drops frames even at the default rate 0.25, which the posenet method suffers
        # from): sane numbers
        assert int(frames) > 0 and all(0 < float(v) < 100 for v in (metric, median_scaled, ratio, oracle))
    assert "scale at the end: estimated" in run.stdout and "scale at the end: stored" in run.stdout


def test_real_video_checks_sfm_truth_and_scores_depth_against_it(tmp_path):
    line = shlex.split(readme_commands(".venv/bin/python -m benchmarks.real_video truth ")[0])  # docs/data.md's
    assert line[4:] == ["bags/synthetic_colon", "--max-frames", "30", "--camera", "known", "SIMPLE_RADIAL"]
    truth = benchmark("real_video", *line[3:], "--json", str(tmp_path / "truth.json"))
    incremental = benchmark("real_video", "truth", "bags/synthetic_colon", "--max-frames", "12", "--mapper",
                            "incremental", "--json", str(tmp_path / "incremental.json"))
    rows = json.loads((tmp_path / "truth.json").read_text()) + json.loads((tmp_path / "incremental.json").read_text())
    assert [(row["mapper"], row["camera"], row["frames"]) for row in rows] == [
        ("global", "known", 30), ("global", "SIMPLE_RADIAL", 30), ("incremental", "known", 12)]
    for row in rows:
        assert row["registered"] == 1.0 and row["rotation_error_deg"] < 0.3 and row["depth_abs_rel"] < 0.08
        focal = "" if row["camera"] == "known" else f" ({row['focal_ratio']:.3f})"
        assert (f"| bags/synthetic_colon | {row['mapper']} | {row['camera']}{focal} | 320x256 | 100% | {row['frames']} "
                "| 100% |" in truth.stdout + incremental.stdout)
    assert rows[0]["focal_ratio"] is None and abs(rows[1]["focal_ratio"] - 1) < 0.05  # found near the true focal
    failed = benchmark("real_video", "truth", "bags/synthetic_colon", "--max-frames", "12", "--camera", "known",
                       "SIMPLE_RADIAL", "--colmap", "extraction.sift.max_num_features=4", "--json",
                       str(tmp_path / "failed.json"))
    assert [row["error"][:22] for row in json.loads((tmp_path / "failed.json").read_text())] == \
        ["COLMAP registered no p"] * 2  # each failure a row; the run goes on to the next
    assert "| bags/synthetic_colon | global | SIMPLE_RADIAL | failed: COLMAP registered no pair" in failed.stdout
    benchmark("real_video", "truth", "bags/synthetic_colon", "--max-frames", "30", "--max-point-error", "0.5",
              "--colmap", "mapping.mapper.bundle_adjustment.ceres.loss_function_type=HUBER", "--json",
              str(tmp_path / "strict.json"))
    strict = json.loads((tmp_path / "strict.json").read_text())[0]
    assert strict["registered"] == 1.0 and strict["points_per_frame"] < rows[0]["points_per_frame"]  # fewer points
    assert strict["rotation_error_deg"] != rows[0]["rotation_error_deg"]  # another bundle adjustment
    sfm_bag = tmp_path / "sfm"
    made = subprocess.run([sys.executable, "-m", "training.sfm", "bags/synthetic_colon", str(sfm_bag), "--max-frames",
                           "30"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert made.returncode == 0, made.stderr[-2000:]
    score = benchmark("real_video", "score", str(sfm_bag), "--models", str(MODEL), "--json", str(tmp_path / "score.json"),
                      "--pictures", str(tmp_path / "pictures"))
    picture = cv2.imread(str(tmp_path / "pictures" / "sfm.png"))
    assert picture.shape == (4 * 256, 3 * 320, 3)  # four frames: the frame, the light's falloff, the model
    assert picture[:, 320:].std() > 10 and f"wrote {tmp_path / 'pictures' / 'sfm.png'}" in score.stdout
    constant, light, model = json.loads((tmp_path / "score.json").read_text())
    assert constant["over_constant"] == 1.0 and all(r["frames"] == 30 and r["points"] > 50 for r in (light, model))
    assert model["correlation"] > 0.7 and model["over_constant"] < 0.8  # the renders are the model's own domain
    assert -1 <= light["correlation"] <= 1 and light["abs_rel"] > 0 and light["abs_rel"] != model["abs_rel"]
    assert "| the light's falloff: depth ∝ 1/√(grey level), blurred | 30 |" in score.stdout
    assert model["p_against_light"] < 0.05  # on renders, the model's own domain, it beats the falloff
    assert f"| {MODEL} | 30 |" in score.stdout and f"| {model['p_against_light']:.2g} |" in score.stdout

    adapted = benchmark("real_video", "adapt", str(sfm_bag), "--out", str(tmp_path / "adapt"), "--also", str(sfm_bag),
                        "--max-steps", "2", "--motion", "sfm", "--json", str(tmp_path / "adapt.json"))
    first, again = json.loads((tmp_path / "adapt.json").read_text())
    assert first["steps"] == 2 and first["bag"] == again["bag"] == str(sfm_bag)
    assert first["p_abs_rel"] is None or 0 <= first["p_abs_rel"] <= 1
    start, adapted_row = first["rows"][2:]
    assert start["abs_rel"] == pytest.approx(model["abs_rel"]) and adapted_row["name"].endswith("model.pt")
    assert f"adapted on {sfm_bag} (motion sfm)" in adapted.stdout
    assert "paired t-test, starting against adapted" in adapted.stdout
    assert load_model(tmp_path / "adapt" / "model.pt").provenance["motion"] == "sfm"
