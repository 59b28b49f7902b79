"""Every probe of benchmarks/probes/ run as a user runs it (`python -m`), at toy size: on a real bag and a real
two-step run where it reads training triplets or checkpoints, on the sample bag and the bundled model where it
runs depth_node. two_view and training_curves are run in tests/test_two_view.py; demo_runs reads the run of the
demo's own test (tests/test_depth_node.py), and its table is tested here."""
import ast
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from monopcc.data.dataset import BagTripletDataset
from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.training.trainer import train
from monopcc.training.config import TrainConfig

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "monopcc_efficientnet_synthetic.pt"


def probe(name: str, *argv: str) -> subprocess.CompletedProcess:
    run = subprocess.run([sys.executable, "-m", f"benchmarks.probes.{name}", *argv], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    return run


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    bag = write_synthetic_bag(root / "bag", SyntheticConfig(width=64, height=64, frames=8, seed=4, speed=0.08))
    (root / "data.yaml").write_text(json.dumps({"train": [str(bag)]}))
    return root


@pytest.fixture(scope="module")
def tiny_run(data, tmp_path_factory):
    torch.set_num_threads(1)
    config = TrainConfig(height=64, width=64, batch_size=2, depth_net_kwargs={"width": 8},
                         pose_net_kwargs={"width": 8}, warmup_steps=2, followup_steps=0, checkpoint_every=1,
                         progress=False)
    dataset = BagTripletDataset([data / "bag"], height=64, width=64)
    run_dir = tmp_path_factory.mktemp("run")
    train(config, dataset, run_dir, K_normalised=dataset.bags[0].K_normalised[0])
    return run_dir


def test_probe_ranks_the_truth_first_and_reports_the_true_motion(data, tiny_run):
    run = probe("geometry_probe", str(tiny_run), "1", "--data", str(data / "data.yaml"), "--triplets", "4")
    terms = {m[1].strip(): float(m[2]) for m in re.finditer(r"^([a-z ,]+?)\s+(\d\.\d{5})$", run.stdout, re.M)}
    assert set(terms) == {"truth", "constant depth, true motion", "networks", "their depth, true motion",
                          "their translation, true rotation", "their rotation, true translation"}
    # a one-step network is nearly flat and nearly still: the true motion must explain the frames better
    assert terms["truth"] < terms["constant depth, true motion"] < terms["networks"]
    assert terms["their depth, true motion"] < terms["networks"]
    predicted, true = map(float, re.search(r"predicted / true \(deg\)\s+([\d.]+)/([\d.]+)", run.stdout).groups())
    assert predicted < true and true > 0.05


def test_pose_fit_trains_a_posenet_on_the_true_depth(data):
    run = probe("pose_fit", "--data", str(data / "data.yaml"), "--lr", "1e-3", "--steps", "6", "--every", "3",
                "--height", "64", "--width", "64", "--batch-size", "2", "--pose-net-kwargs", '{"width": 8}',
                "--triplets", "4", "--depth", "true", "constant")
    rows = [json.loads(line) for line in run.stderr.splitlines() if line.startswith("{")]
    assert [(r["depth"], r["step"]) for r in rows] == [("true", 3), ("true", 6), ("constant", 3), ("constant", 6)]
    # the same seed and batches: only the depth differs, so the losses must too
    assert rows[0]["loss"] != rows[2]["loss"]
    assert all(r["true_rotation_deg"] > 0.05 and len(r["axis_correlation"]) == 3 for r in rows)
    # the weights move: the predicted rotation differs between the two reports
    assert rows[0]["rotation_deg"] != rows[1]["rotation_deg"]


def test_rotation_probe_finds_the_true_rotation_and_reads_a_checkpoint(data, tiny_run):
    run = probe("rotation_probe", "--data", str(data / "data.yaml"), "--triplets", "4", "--fit-triplets", "4",
                "--iterations", "8", "--height", "64", "--width", "64", "--threads", "1",
                "--checkpoints", str(tiny_run / "checkpoints" / "step_00000001.pt"))
    terms = {(float(r), float(t)): float(v) for r, t, v in
             re.findall(r"rotation ×(\S+)\s+translation ×(\S+)\s+(\d\.\d{5})", run.stdout)}
    assert len(terms) == 9
    # the true motion explains the frames best; reversing the rotation or dropping all motion does worse
    assert terms[1, 1] == min(terms.values()) and terms[1, 1] < terms[-1, 1] and terms[1, 1] < terms[0, 0]
    fitted = [float(m) for m in re.findall(r"iteration\s+\d+ (\d\.\d{5})", run.stdout)]
    assert len(fitted) == 4 and fitted[-1] < fitted[0]  # the free rotations descend the term
    matrices = re.findall(r"against its (rotation|translation) \(columns\)\n((?:.*\n){3})", run.stdout)
    assert [kind for kind, _ in matrices] == ["rotation", "translation"]


def test_depth_fit_trains_the_depth_net_with_the_true_motion_and_with_the_pose_net(data, tiny_run):
    bag = json.loads((data / "data.yaml").read_text())["train"][0]
    (data / "with_val.yaml").write_text(json.dumps({"train": [bag], "val": [bag]}))
    run = probe("depth_fit", "--data", str(data / "with_val.yaml"), "--init", str(tiny_run / "model.pt"),
                "--steps", "2", "--every", "1", "--validate-frames", "4", "--batch-size", "2")
    rows = [json.loads(line) for line in run.stderr.splitlines() if line.startswith("{")]
    assert [(r["motion"], r["step"]) for r in rows] == [("true", 1), ("true", 2), ("networks", 1), ("networks", 2)]
    # same start, same first batch: only the motion differs, so the first losses must too
    assert rows[0]["loss"] != rows[2]["loss"]
    # the DepthNet trains in both arms: its validation score moves
    assert rows[0]["val_abs_rel"] != rows[1]["val_abs_rel"] and rows[2]["val_abs_rel"] != rows[3]["val_abs_rel"]
    assert len(re.findall(r"^\s+(true|networks)\s+\d+ ", run.stdout, re.M)) == 4


def test_perturbed_motion_composes_a_rigid_error_of_the_given_spread():
    from benchmarks.probes.depth_fit import perturbed_motion
    from monopcc.geometry import transformation_from_parameters
    count = 4000
    T = transformation_from_parameters(torch.randn(count, 1, 3, dtype=torch.float64) * 0.1,
                                       torch.randn(count, 1, 3, dtype=torch.float64) * 1e-3)
    T = T.reshape(count // 2, 2, 4, 4)
    noisy = perturbed_motion(T, 3e-4, 0.005, torch.Generator().manual_seed(0))
    error = torch.linalg.inv(T) @ noisy
    R = error[..., :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-12)
    assert error[..., :3, 3].std().item() == pytest.approx(3e-4, rel=0.05)
    # the rotation angle of N(0, σ²) per axis: a Maxwell distribution, mean 2σ·sqrt(2/π)
    angle = torch.arccos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert angle.mean().item() == pytest.approx(2 * 0.005 * (2 / torch.pi) ** 0.5, rel=0.05)
    assert torch.equal(perturbed_motion(T, 0.0, 0.0, torch.Generator().manual_seed(0)), T)


def test_depth_fit_noisy_arm_without_noise_is_the_true_arm(data, tiny_run):
    bag = json.loads((data / "data.yaml").read_text())["train"][0]
    (data / "with_val.yaml").write_text(json.dumps({"train": [bag], "val": [bag]}))
    common = ("--data", str(data / "with_val.yaml"), "--init", str(tiny_run / "model.pt"), "--steps", "1",
              "--every", "1", "--validate-frames", "4", "--batch-size", "2", "--motion", "true", "noisy")
    runs = [probe("depth_fit", *common, "--noise-mm", mm, "--noise-deg", mm) for mm in ("0", "2")]
    rows = [[json.loads(line) for line in run.stderr.splitlines() if line.startswith("{")] for run in runs]
    (true_0, noisy_0), (true_2, noisy_2) = rows
    assert noisy_0["motion"] == "noisy" and noisy_0["loss"] == true_0["loss"]
    assert true_2["loss"] == true_0["loss"] and noisy_2["loss"] != true_2["loss"]  # 2 mm, 2° per axis moves it
    assert "noisy motion: 2 mm, 2° per axis" in runs[1].stdout


def test_saturation_reads_every_checkpoint_of_the_run(data, tiny_run):
    run = probe("saturation", str(tiny_run), str(data / "bag"), "--every", "1", "--frames", "8")
    rows = [json.loads(line) for line in run.stderr.splitlines() if line.startswith("{")]
    assert [r["step"] for r in rows] == [1, 2]
    assert re.findall(r"^\s*(\d+)\s+[\d.]+/\s*[\d.]+/\s*[\d.]+\s+[\d.]+%", run.stdout, re.M) == ["1", "2"]
    for r in rows:
        p1, p50, p99 = r["sigmoid_percentiles"]
        assert 0 < p1 <= p50 <= p99 < 1 and 0 <= r["saturated_share"] <= 1
        assert 0.1 <= r["median_depth"] <= 100  # the model's depth range
        assert 0 < r["abs_rel"] < 1 and 0 < r["floor_abs_rel"] < 1 and -1 <= r["correlation"] <= 1
        assert r["translation"] > 0 and math.isfinite(r["translation_correlation"])
    assert rows[0]["sigmoid_percentiles"] != rows[1]["sigmoid_percentiles"]  # the weights moved between them


def test_loss_probe_prefers_the_true_geometry_in_both_objectives():
    from monopcc.data.synthetic import PERTURBATIONS
    run = probe("loss_probe", "--height", "32", "--width", "40", "--targets", "2")
    rows = re.findall(r"^\| 0\.12 m/s, noise 0\.002 \| (\S+) \| (forward|cycle) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| "
                      r"([\d.]+) \| ([\d.]+) \|$", run.stdout, re.M)
    assert [row[:2] for row in rows] == [(p, o) for p in PERTURBATIONS for o in ("forward", "cycle")]
    losses = {row[:2]: [float(v) for v in row[2:]] for row in rows}
    for truth, constant, half_translation, identity, signal in losses.values():
        assert 0 < truth < min(constant, half_translation, identity)
        # the signal is printed to 0.01 and computed from the unrounded losses, printed to 0.0001
        rounding = 0.005 + constant / truth * 0.00005 * (1 / truth + 1 / constant)
        assert signal == pytest.approx(constant / truth, abs=rounding)
    assert losses["global", "forward"][0] > losses["none", "forward"][0]  # a brightness change the warp cannot undo


def test_loss_probe_reads_a_scene_family_s_own_scenes():
    run = probe("loss_probe", "--family", "sinus", "--family-seeds", "1000", "--perturbations", "none",
                "--targets", "2")
    rows = re.findall(r"^\| sinus 1000 \| none \| (forward|cycle) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| "
                      r"([\d.]+) \|$", run.stdout, re.M)
    assert [row[0] for row in rows] == ["forward", "cycle"], run.stdout
    assert all(0 < float(row[1]) for row in rows) and "of sinus scenes [1000]" in run.stdout


def _step_times(stdout: str) -> dict:
    pattern = (r"^  (wall|cpu)\s+time  warm-up ([\d.]+) s \(min ([\d.]+)\), follow-up ([\d.]+) s \(min ([\d.]+)\); "
               r"ratio ([\d.]+) \(medians\), ([\d.]+) \(minimums\)$")
    return {m[0]: [float(v) for v in m[1:]] for m in re.findall(pattern, stdout, re.M)}


def test_step_ratio_times_both_steps_on_both_clocks():
    run = probe("step_ratio", "--height", "64", "--width", "64", "--batch-size", "1", "--repeats", "2",
                "--threads", "1")
    times = _step_times(run.stdout)
    assert set(times) == {"wall", "cpu"}
    for warm, warm_min, follow, follow_min, ratio, ratio_min in times.values():
        assert 0 < warm_min <= warm and 0 < follow_min <= follow
        assert ratio == pytest.approx(follow / warm, abs=0.006 + 0.001 * (1 + ratio) / warm)  # printed rounded
    assert "target: follow-up <= 1.6 x warm-up" in run.stdout


def test_decoder_widths_times_every_width_beside_the_lite_net():
    from benchmarks.probes.decoder_widths import WIDTHS
    run = probe("decoder_widths", "--size", "64x64", "--repeats", "1", "--threads", "1")
    rows = re.findall(r"^\| (.+?) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|$", run.stdout, re.M)
    assert [name for name, *_ in rows] == ["lite (ResNet18)"] + [f"efficientnet_lite0 {w}" for w in WIDTHS]
    median, _, parameters, ratio = (list(map(float, column)) for column in list(zip(*rows))[1:])
    assert all(m > 0 for m in median) and ratio[0] == 1.0
    assert ratio == pytest.approx([m / median[0] for m in median], abs=0.01 + 0.1 / median[0])
    assert parameters[1:] == sorted(parameters[1:], reverse=True)  # WIDTHS runs from the widest decoder down


def test_concurrency_runs_both_schedules_for_both_networks():
    run = probe("concurrency", "--sizes", "64x64", "--threads", "2", "1", "--repeats", "2")
    rows = re.findall(r"^  (sequential|two threads)\s+threads (\d)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)×$", run.stdout, re.M)
    assert [(r[0], r[1]) for r in rows] == [("sequential", "2"), ("two threads", "2"),
                                            ("sequential", "1"), ("two threads", "1")] * 2
    assert all(float(r[2]) > 0 for r in rows)
    assert [float(r[4]) for r in rows][::4] == [1.0, 1.0]  # each network's first row is its reference
    assert "efficientnet_lite0 DepthNet" in run.stdout and "lite (random) DepthNet" in run.stdout


@pytest.mark.parametrize("path", sorted((REPO / "benchmarks" / "probes").glob("*.py")), ids=lambda path: path.stem)
def test_each_probe_names_its_question_and_the_results_section_with_the_answer(path):
    question, answer = ast.get_docstring(ast.parse(path.read_text())).splitlines()[:2]
    assert question.endswith("?") and answer.startswith("Answer: benchmarks/RESULTS.md, ")
    headings = [line.lstrip("#").strip().lower() for line in (REPO / "benchmarks" / "RESULTS.md").read_text().splitlines()
                if line.startswith("#")]
    titles = re.findall(r'"([^"]+)"', answer)
    assert titles and all(any(title.lower() in heading for heading in headings) for title in titles), titles


def test_scale_window_scores_each_window_flow_size_and_hand_eye_error_on_the_sample_bag():
    run = probe("scale_window", str(REPO / "bags" / "synthetic_colon"), "--max-frames", "12", "--from-frame", "6",
                "--windows", "1", "3", "--flow-scale", "1", "0.5", "--hand-eye-error", "0", "5")
    rows = re.findall(r"flow at ([0-9.]+)× the image, window +(\d+)(?:, hand-eye error (\d+)° \(axis (\d)\))?: "
                      r"metric Abs Rel ([0-9.]+), ([0-9.]+)× the median-scaled \((\d+) frames measured\)", run.stdout)
    assert [r[:4] for r in rows] == [(scale, window, degrees, axis) for scale in ("1", "0.5") for window in ("1", "3")
                                     for degrees, axis in (("", ""), ("5", "0"), ("5", "1"), ("5", "2"))], run.stdout
    assert all(0 < float(r[4]) < 1 and float(r[5]) > 0 and 0 < int(r[6]) <= 11 for r in rows), run.stdout
    exact = {(r[0], r[1]): float(r[4]) for r in rows if not r[2]}
    assert all(float(r[4]) != exact[r[0], r[1]] for r in rows if r[2]), run.stdout  # the error reaches the scale


def test_threads_compares_the_network_time_in_the_node_with_the_engine_alone(ros_domain):
    run = probe("threads", "--model", str(MODEL), "--backends", "channels_last", "--policies", "passive",
                    "--blocks", "1", "--seconds", "2", "--frames", "3", "--input-size", "64x64", "--rate", "10")
    row = re.search(r"^\s+0\s+channels_last\s+passive\s+([\d.]+)\s+(\d+)/(\d+)\s+([\d.]+)/([\d.]+)\s+([\d.]+)/([\d.]+)"
                    r"\s+([\d.]+)\s+([\d.]+)$", run.stdout, re.M)
    assert row, run.stdout
    out_hz, dropped, received, _, p95, in_node, _, alone, gap = row.groups()
    assert 0 < float(out_hz) <= 12 and 0 <= int(dropped) < int(received)
    ratio, printed = float(in_node) / float(alone), 0.05  # the times are printed to 0.1 ms, the gap to 0.01
    assert float(gap) == pytest.approx(ratio, abs=ratio * (printed / float(in_node) + printed / float(alone)) + 0.005)
    assert "channels_last    passive: gap" in run.stdout


def test_depth_range_lists_the_ground_truth_depth_quantiles_of_each_set():
    run = probe("depth_range", str(REPO / "bags" / "synthetic_colon"), "--every", "20")
    row = next(line for line in run.stdout.splitlines() if "synthetic_colon" in line).split("|")
    nearest, *_, farthest = (float(cell) for cell in row[2:-1])
    assert 5 < nearest < farthest <= 150.0 + 1e-3, run.stdout  # mm; the renderer's far cap is 150 mm


def test_first_contact_times_a_publisher_and_subscriber_pair_per_transport(ros_domain):
    # ros_domain sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, under which rmw_fastrtps would use shared memory
    # whatever FASTDDS_BUILTIN_TRANSPORTS says: the UDPv4 trials must still run without it
    run = probe("first_contact", "--trials", "2", "--messages", "10")
    trials = re.findall(r"trial\s+\d (\S+)\s+longest publish\(\)\s+([\d.]+) ms, longest reception gap\s+([\d.]+) ms, "
                        r"received (\d+)/(\d+), shared memory (yes|no)", run.stdout)
    assert {t[0] for t in trials} == {"DEFAULT", "UDPv4"}, run.stdout  # a pair that hangs is reported, not fatal
    for transport, publish_ms, gap_ms, received, sent, shared_memory in trials:
        assert int(sent) == 10 and 0 < int(received) <= 10, run.stdout  # the pair did talk, over each transport
        assert float(publish_ms) > 0 and float(gap_ms) > 0
        assert shared_memory == ("yes" if transport == "DEFAULT" else "no"), run.stdout
    rows = re.findall(r"^\| (DEFAULT|UDPv4) \| 2 \| ([012]) \| ([012]) \| ([012]) \| ([012]) \| ([01]) \|",
                      run.stdout, re.M)
    assert [r[0] for r in rows] == ["DEFAULT", "UDPv4"], run.stdout


def test_demo_runs_tests_each_preroll_against_the_first():
    from benchmarks.probes.demo_runs import table
    rows = ([{"preroll": 3.0, "met": True, "stalled": False, "p95_ms": 20.0}] * 10
            + [{"preroll": 0.0, "met": i >= 6, "stalled": True, "p95_ms": 30.0} for i in range(10)]
            + [{"preroll": 0.0, "failed": "demo: …"}])
    lines = table(rows, [3.0, 0.0]).splitlines()
    assert lines[2] == "| 3 s | 10 | 10 | 0 | 0 | 20.0 | 1 / 1 |"
    # 6 misses of 10 against none of 10: Fisher p 0.0108; all 10 stalled against none: p 1.08e-05
    assert lines[3] == "| 0 s | 10 | 4 | 10 | 1 | 30.0 | 0.0108 / 1.08e-05 |"


def test_synthetic_speed_renders_and_writes_a_bag():
    run = probe("synthetic_speed", "--frames", "2", "--width", "32", "--height", "32", "--workers", "1")
    rendered = re.search(r"^workers=1: (\d+) frames in ([\d.]+) s = ([\d.]+) frames/s .*; CPU ([\d.]+) s", run.stdout,
                         re.M)
    assert rendered and rendered[1] == "2" and float(rendered[4]) > 0
    seconds = float(rendered[2])
    assert float(rendered[3]) == pytest.approx(2 / seconds, abs=0.006 + 0.11 / seconds ** 2)  # printed rounded
    assert re.search(r"^compressed mcap bag with workers=1: [\d.]+ s, CPU [\d.]+ s, [\d.]+ MB", run.stdout, re.M)


def test_light_response_finds_the_renders_falloff_and_the_model_s_answer_to_it():
    """On the sample bag (a render through a response of γ 2.2: I ∝ d^(−2/2.2)), the grey level's best exponent is
    near γ/2, not the linear camera's ½, and the bundled model, trained on such renders, is best on its own input."""
    from benchmarks.common import SAMPLE_BAG
    run = probe("light_response", str(SAMPLE_BAG), "--exponents", "0.35", "1.0", "--model", str(MODEL),
                "--input-powers", "1", "3")
    rows = {cells[1]: float(cells[2]) for cells in (line.split(" | ") for line in run.stdout.splitlines()
                                                   if line.startswith(f"| {SAMPLE_BAG.name} "))}
    assert len(rows) == 4, run.stdout
    assert rows["grey^(−1)"] < rows["grey^(−0.35)"], rows
    assert rows[f"{MODEL.name}, input^1"] < rows[f"{MODEL.name}, input^3"] < 1, rows


def test_sfm_minimum_adjusts_the_same_tracks_from_the_truth_and_from_other_starts():
    """On 12 sample frames, whose reconstruction is right, bundle adjustment from the true poses ends where the
    mapper's did (the same cost, the truth within 0.1°), and so does the restart from the two views; each start is a
    row."""
    from benchmarks.common import SAMPLE_BAG
    run = probe("sfm_minimum", str(SAMPLE_BAG), "--max-frames", "12", "--towards", "0.5", "--straight")
    rows = {}
    for line in run.stdout.splitlines():
        label = next((s for s in ("mapper", "truth", "towards 0.5", "two views", "forward", "backward")
                      if line.startswith(s + " ")), None)
        if label:
            rows[label] = line[len(label):].split()
    assert set(rows) == {"mapper", "truth", "towards 0.5", "two views", "forward", "backward"}, run.stdout
    mapper, truth, two_views = (list(map(float, rows[k])) for k in ("mapper", "truth", "two views"))
    assert truth[2] == pytest.approx(mapper[2], rel=0.01) and truth[3] < 0.1 and mapper[3] < 0.1, rows
    assert two_views[2] == pytest.approx(mapper[2], rel=0.05) and two_views[3] < 0.1, rows  # the same minimum
    assert "12 of 12 frames registered" in run.stdout
