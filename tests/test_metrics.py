"""Depth and pose metrics against the official evaluate_depth.py / evaluate_pose.py cases."""
import numpy as np
import pytest

from monopcc.evaluation import metrics


@pytest.fixture(scope="module")
def depth_ref(reference_dir):
    return dict(np.load(reference_dir / "ref_compute_errors.npz"))


@pytest.fixture(scope="module")
def pose_ref(reference_dir):
    return dict(np.load(reference_dir / "ref_pose_metrics.npz"))


def _as_list(errors):
    return [errors[name] for name in metrics.DEPTH_ERROR_NAMES]


def test_compute_depth_errors_matches_reference(depth_ref):
    np.testing.assert_allclose(_as_list(metrics.compute_depth_errors(depth_ref["direct_gt"], depth_ref["direct_pred"])),
                               depth_ref["direct_errors"], rtol=1e-10)
    np.testing.assert_allclose(
        _as_list(metrics.compute_depth_errors(depth_ref["gt_masked"], depth_ref["pred_masked_scaled_clipped"])),
        depth_ref["errors"], rtol=1e-6)


def test_evaluate_depth_image_follows_official_steps(depth_ref):
    errors, ratio = metrics.evaluate_depth_image(depth_ref["gt_depth_full"], depth_ref["pred_disp_full"],
                                                 min_depth=0.1, max_depth=150.0, median_scaling=True)
    assert ratio == pytest.approx(float(depth_ref["ratio"]), rel=1e-6)
    np.testing.assert_allclose(_as_list(errors), depth_ref["errors"], rtol=1e-5)


def test_evaluate_depth_image_without_median_scaling_differs(depth_ref):
    errors, ratio = metrics.evaluate_depth_image(depth_ref["gt_depth_full"], depth_ref["pred_disp_full"],
                                                 min_depth=0.1, max_depth=150.0, median_scaling=False)
    assert ratio == 1.0
    assert errors["abs_rel"] > 2 * depth_ref["errors"][0]


def test_evaluate_depth_image_ignores_nan_and_rejects_empty(depth_ref):
    gt = depth_ref["gt_depth_full"].copy()
    gt[~depth_ref["mask"]] = np.nan
    errors, _ = metrics.evaluate_depth_image(gt, depth_ref["pred_disp_full"], min_depth=0.1, max_depth=150.0)
    np.testing.assert_allclose(_as_list(errors), depth_ref["errors"], rtol=1e-5)
    with pytest.raises(ValueError, match="no ground-truth pixel"):
        metrics.evaluate_depth_image(np.zeros((4, 4)), np.ones((2, 2)), min_depth=0.1)


def test_pose_metrics_match_reference(pose_ref):
    gt_xyz, gt_rs = metrics.accumulate_local_poses(pose_ref["gt_local_poses"])
    pred_xyz, pred_rs = metrics.accumulate_local_poses(pose_ref["pred_local_poses"])
    np.testing.assert_allclose(gt_xyz, pose_ref["gt_local_xyzs"], atol=1e-12)
    np.testing.assert_allclose(pred_rs, pose_ref["pred_rs"], atol=1e-12)
    assert metrics.compute_ate(gt_xyz, pred_xyz) == pytest.approx(float(pose_ref["ate"]), rel=1e-10)
    assert metrics.compute_re(gt_rs, pred_rs) == pytest.approx(float(pose_ref["re_gt_first"]), rel=1e-9)
    assert metrics.compute_re(gt_rs, pred_rs) == pytest.approx(float(pose_ref["re_as_called_in_evaluate"]), rel=1e-6)
    assert metrics.compute_ate(pose_ref["direct_gt_xyz"], pose_ref["direct_pred_xyz"]) == pytest.approx(
        float(pose_ref["direct_ate"]), rel=1e-10)


def test_ate_is_scale_invariant_and_re_zero_for_exact_rotation(pose_ref):
    gt_xyz, gt_rs = metrics.accumulate_local_poses(pose_ref["gt_local_poses"])
    assert metrics.compute_ate(gt_xyz, 3.0 * gt_xyz) < 1e-12
    assert metrics.compute_re(gt_rs, gt_rs) < 1e-7


def test_evaluate_pose_snippets_runs_the_official_loop(pose_ref):
    gt, pred = pose_ref["gt_local_poses"], pose_ref["pred_local_poses"]
    ates, res = metrics.evaluate_pose_snippets(gt, pred)
    assert ates.shape == res.shape == (len(gt) - 1,)
    assert ates[0] == pytest.approx(float(pose_ref["ate"]), rel=1e-10)
    assert res[0] == pytest.approx(float(pose_ref["re_gt_first"]), rel=1e-9)
    with pytest.raises(ValueError, match="matching"):
        metrics.evaluate_pose_snippets(gt, pred[:2])


def test_path_length_ratio_is_the_odometry_scale_over_each_snippet(pose_ref):
    gt = np.array(pose_ref["gt_local_poses"], dtype=np.float64)
    half = gt.copy()
    half[:, :3, 3] *= 0.5
    ratios = metrics.path_length_ratios(gt, half)
    assert ratios.shape == (len(gt) - 1,) and np.allclose(ratios, 0.5)
    # A wrong direction keeps the distance travelled; the ratio measures scale, not heading
    flipped = gt.copy()
    flipped[:, :3, 3] *= -1
    assert np.allclose(metrics.path_length_ratios(gt, flipped), 1.0)
    still = gt.copy()
    still[:, :3, 3] = 0.0
    assert metrics.path_length_ratios(still, gt).size == 0  # no true path, no ratio
    with pytest.raises(ValueError, match="matching"):
        metrics.path_length_ratios(gt, half[:2])


def test_local_motions_are_what_accumulate_local_poses_chains_back(pose_ref):
    xyz, rotations = metrics.accumulate_local_poses(pose_ref["gt_local_poses"])
    poses = np.tile(np.eye(4), (len(xyz), 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rotations, xyz
    odom_T_cam = np.array([[0, 0, 1, 0.5], [-1, 0, 0, 0.2], [0, -1, 0, 0.1], [0, 0, 0, 1.0]]) @ poses  # any fixed frame
    assert np.allclose(metrics.local_motions(odom_T_cam), pose_ref["gt_local_poses"], atol=1e-12)


def test_range_saturation_counts_the_valid_pixels_at_each_end_of_the_model_s_range():
    from monopcc.evaluation.metrics import range_saturation
    gt = np.full((4, 6), 0.05, np.float32)
    gt[0] = np.nan  # not counted
    depth = np.full((4, 6), 3.0, np.float32)  # model units, range 0.1 … 100
    depth[1, :3] = 0.1 * 1.005  # at the near end (within 1 %)
    depth[1, 3:] = 0.1 * 1.05   # near, but inside the range
    depth[2, :2] = 100.0        # at the far end
    shares = range_saturation(gt, 1 / depth, 0.1, 100.0)
    assert shares == {"range_saturation_near": pytest.approx(3 / 18), "range_saturation_far": pytest.approx(2 / 18)}
    assert range_saturation(gt, 1 / np.full((4, 6), 3.0, np.float32), 0.1, 100.0)["range_saturation_near"] == 0
