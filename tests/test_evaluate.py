"""training/evaluate.py on a real bag with ground truth: report files, metric scaling, paired t-test, alignment."""
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import ttest_rel

from monopcc.data.synthetic import SCARED_K_NORMALISED, SyntheticConfig, write_synthetic_bag
from monopcc.evaluation.corruption import CORRUPTION_LEVELS, corrupt, corruption_list
from monopcc.evaluation.metrics import DEPTH_ERROR_NAMES
from monopcc.evaluation.scoring import (EvalSettings, Evaluation, align_trajectory, degradation_test, evaluate_model,
                                        paired_test)
from monopcc.inference.model_file import resolve_model
from random_model import random_model_file
from training.evaluate import main

FRAMES = 6


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """Ground truth at 96×64, so predictions (64×64 network input) must be resized to it."""
    return write_synthetic_bag(tmp_path_factory.mktemp("bag") / "eval",
                               SyntheticConfig(width=96, height=64, frames=FRAMES, seed=5), compressed=True)


def _export(path, seed, metric_scale=1.0):
    """Narrow random networks: these tests are about the scoring, and such a model evaluates in a moment."""
    return random_model_file(path, width=16, input_width=64, seed=seed, K_normalised=SCARED_K_NORMALISED,
                             metric_scale=metric_scale)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    return _export(folder / "a.pt", 0), _export(folder / "b.pt", 1)


def test_report_folder_has_metrics_pictures_and_trajectory(bag, models, tmp_path):
    assert main([str(bag), "--model", str(models[0]), "--report", str(tmp_path), "--pictures", "2",
                 "--dataset", "scared"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    model = summary["models"][0]
    assert model["frames"] == FRAMES and 0 < model["abs_rel"] < 10 and 0 <= model["a1"] <= 1
    assert model["snippets"] == FRAMES - 2 and np.isfinite(model["ate_mean"]) and np.isfinite(model["re_mean"])
    assert summary["settings"]["gt_max_depth"] == 0.15 and summary["settings"]["median_scaling"] is True
    per_frame = json.loads((tmp_path / "per_frame.json").read_text())[str(models[0])]
    assert len(per_frame) == FRAMES
    assert np.mean([r["abs_rel"] for r in per_frame]) == pytest.approx(model["abs_rel"])
    errors = sorted((tmp_path / "error_maps").glob("*.png"))
    previews = sorted((tmp_path / "previews").glob("*.png"))
    assert len(errors) == len(previews) == 2
    assert cv2.imread(str(errors[0])).shape == (64, 96, 3)  # the ground truth's resolution
    assert cv2.imread(str(previews[0])).shape == (64, 3 * 96, 3)  # input | prediction | ground truth
    assert (tmp_path / "trajectory.png").stat().st_size > 1000
    assert "| abs_rel |" in (tmp_path / "summary.md").read_text().replace("abs_rel | sq_rel", "abs_rel |")


def test_metric_scale_without_median_scaling_equals_median_scaling_at_that_ratio(bag, models, tmp_path):
    one_frame = EvalSettings(max_frames=1, pictures=0)
    median = evaluate_model(resolve_model(models[0]), [bag], one_frame)
    ratio = median.rows[0]["ratio"]
    calibrated = _export(tmp_path / "calibrated.pt", 0, metric_scale=ratio)
    metric = evaluate_model(resolve_model(calibrated), [bag], EvalSettings(max_frames=1, pictures=0,
                                                                            median_scaling=False))
    assert metric.rows[0]["ratio"] == 1.0
    assert metric.rows[0]["abs_rel"] == pytest.approx(median.rows[0]["abs_rel"], rel=1e-5)
    unscaled = evaluate_model(resolve_model(models[0]), [bag], EvalSettings(max_frames=1, pictures=0,
                                                                            median_scaling=False))
    assert unscaled.rows[0]["abs_rel"] > 2 * median.rows[0]["abs_rel"]


def test_path_ratio_reads_the_odometry_at_the_stored_metric_scale(bag, models, tmp_path):
    settings = EvalSettings(pictures=0)
    unit = evaluate_model(resolve_model(models[0]), [bag], settings).summary()
    scaled = evaluate_model(resolve_model(_export(tmp_path / "scaled.pt", 0, metric_scale=2.5)), [bag],
                            settings).summary()
    assert unit["snippets"] == FRAMES - 2 and unit["path_ratio_mean"] > 0
    assert scaled["path_ratio_mean"] == pytest.approx(2.5 * unit["path_ratio_mean"], rel=1e-6)
    assert scaled["ate_mean"] == pytest.approx(unit["ate_mean"], rel=1e-6)  # ATE fits its own scale


def test_compare_reports_paired_t_test_p_values_per_metric(bag, models, tmp_path):
    assert main([str(bag), "--compare", str(models[0]), str(models[1]), "--report", str(tmp_path),
                 "--pictures", "0"]) == 0
    document = json.loads((tmp_path / "summary.json").read_text())
    per_frame = json.loads((tmp_path / "per_frame.json").read_text())
    a, b = ([r["abs_rel"] for r in per_frame[str(m)]] for m in models)
    comparison = document["comparison"]
    assert comparison["abs_rel"]["p_value"] == pytest.approx(ttest_rel(a, b).pvalue)
    assert comparison["abs_rel"]["a"] == pytest.approx(np.mean(a)) and comparison["abs_rel"]["n"] == FRAMES
    assert set(comparison) >= {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "ate", "re"}
    assert "p-value" in (tmp_path / "summary.md").read_text()


def test_a_bag_or_model_it_cannot_read_is_one_line_naming_the_file(bag, models, tmp_path, capsys):
    (tmp_path / "junk.pt").write_text("not a model")
    assert main([str(tmp_path / "missing"), "--model", str(models[0]), "--report", str(tmp_path / "a")]) == 2
    assert main([str(bag), "--model", str(tmp_path / "junk.pt"), "--report", str(tmp_path / "b")]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert errors[0].startswith(f"monopcc-evaluate: cannot open bag {tmp_path / 'missing'}") and len(errors) == 2
    assert errors[1] == f"monopcc-evaluate: {tmp_path / 'junk.pt'}: not a readable model file: it is text, not a " \
                        "file written by torch.save"


def test_paired_test_refuses_different_frames():
    row = dict.fromkeys(DEPTH_ERROR_NAMES, 0.1) | {"bag": "x", "ratio": 1.0}
    a = Evaluation("a", rows=[row | {"stamp_ns": 0}, row | {"stamp_ns": 1}])
    b = Evaluation("b", rows=[row | {"stamp_ns": 0}, row | {"stamp_ns": 2}])
    with pytest.raises(ValueError, match="different frames"):
        paired_test(a, b)


def test_trajectory_alignment_recovers_a_similarity_transform():
    rng = np.random.default_rng(0)
    gt = np.cumsum(rng.normal(size=(20, 3)), axis=0)
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    pred = (0.37 * (R @ gt.T)).T + np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(align_trajectory(gt, pred), gt, atol=1e-9)


def test_corruptions_follow_their_definitions():
    rng = np.random.default_rng(0)
    image = rng.integers(30, 200, size=(16, 20, 3), dtype=np.uint8)
    value = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)[..., 2].astype(float)
    for severity, shift in enumerate(CORRUPTION_LEVELS["brightness"], 1):
        brighter = cv2.cvtColor(corrupt(image, "brightness", severity, rng), cv2.COLOR_RGB2HSV)[..., 2]
        assert np.abs(brighter - np.minimum(value + 255 * shift, 255)).max() <= 2
    low = corrupt(image, "contrast", 5, rng).astype(float)
    assert low.std() == pytest.approx(0.05 * image.astype(float).std(), rel=0.2)
    assert low.mean() == pytest.approx(image.mean(), abs=1)
    dark = cv2.cvtColor(corrupt(image, "darkening", 5, rng), cv2.COLOR_RGB2HSV)[..., 2]
    assert np.abs(dark - 0.2 * value).max() <= 2
    assert not np.array_equal(corrupt(image, "global+local", 1, rng), image)
    assert len(corruption_list(["all"])) == 17
    with pytest.raises(ValueError, match="severities 1..5"):
        corrupt(image, "contrast", 6, rng)
    with pytest.raises(ValueError, match="unknown corruption"):
        corruption_list(["fog"])


def test_corruption_report_and_degradation_test(bag, tmp_path):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    _export(a, 0)
    _export(b, 1)
    report = tmp_path / "robust"
    assert main([str(bag), "--compare", str(a), str(b), "--report", str(report), "--pictures", "0",
                 "--corruption", "brightness", "global"]) == 0
    document = json.loads((report / "corruption.json").read_text())
    assert [(r["corruption"], r["severity"]) for r in document["corrupted"]] == \
        [("brightness", s) for s in range(1, 6)] + [("global", 1)]
    assert cv2.imread(str(report / "corruption.png")) is not None
    settings = EvalSettings(pictures=0)
    models = [resolve_model(p) for p in (a, b)]
    clean = [evaluate_model(m, [bag], settings) for m in models]
    worst = [evaluate_model(m, [bag], settings, corruption=("brightness", 5)) for m in models]
    test = degradation_test(clean[0], worst[0], clean[1], worst[1])
    row = document["corrupted"][4]
    assert row["a_vs_b"]["ratio"] == pytest.approx(test["ratio"], rel=1e-6)
    for index in range(2):
        expected = worst[index].summary()["abs_rel"] / clean[index].summary()["abs_rel"] - 1
        assert row["models"][index]["relative_degradation"] == pytest.approx(expected, rel=1e-6)


def test_scale_from_odometry_scores_metric_depth_at_the_scale_of_the_recorded_poses(tmp_path, capsys):
    """`monopcc-evaluate --scale-from-odometry` on the sample bag: the first frame takes the stored scale, later
    ones the scale measured from the bag's odometry and each frame's two-view length at its depth (causally;
    the first pairs, which barely move, are flagged), and the summary gives the metric Abs Rel from frame 30 on;
    median scaling is off."""
    from conftest import REPO
    report = tmp_path / "report"
    assert main([str(REPO / "bags" / "synthetic_colon"), "--model",
                 str(REPO / "models" / "monopcc_efficientnet_synthetic.pt"), "--scale-from-odometry", "--max-frames", "40",
                 "--pictures", "0", "--report", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "metric Abs Rel from frame 30 on, at the scale from the recorded poses" in printed
    rows, = json.loads((report / "per_frame.json").read_text()).values()
    assert rows[0]["scale_source"] == "stored" and rows[0]["ratio"] == 1.0
    assert {r["scale_source"] for r in rows[15:]} == {"estimated"}
    assert len({round(r["scale"], 6) for r in rows[15:]}) > 5  # it follows the recording, frame by frame
