"""Evaluation metrics as in the paper's tables: depth errors (Table 1) and ATE / RE of pose snippets.

They follow the official evaluation: per image median scaling, masking and clipping before the
errors; pose snippets of 5 frames aligned at their first frame with one least-squares scale.
"""
import cv2
import numpy as np

from monopcc.geometry import saturated_shares

DEPTH_ERROR_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
TRACK_LENGTH = 5


def compute_depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict:
    """Abs Rel, Sq Rel, RMSE, RMSE log and δ < 1.25, 1.25², 1.25³ of valid depths (N,) each."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape or gt.size == 0:
        raise ValueError(f"need equal, non-empty depth arrays, got {gt.shape} and {pred.shape}")
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25 ** 2)),
        "a3": float(np.mean(thresh < 1.25 ** 3)),
    }


def evaluate_depth_image(gt_depth: np.ndarray, pred_disp: np.ndarray, min_depth: float = 1e-3,
                         max_depth: float = 150.0, median_scaling: bool = True,
                         scale_factor: float = 1.0) -> tuple:
    """Errors of one predicted disparity map against ground-truth depth, the official way.

    gt_depth (H,W), invalid pixels outside (min_depth, max_depth) or NaN; pred_disp (h,w) the
    scaled disparity from `disp_to_depth`, resized to (H,W). Steps: depth = 1/disp, mask, times
    `scale_factor`, median scaling (ratio = median(gt)/median(pred)) when asked, clip to the range.
    Returns (errors dict, ratio; 1.0 without median scaling).
    """
    gt_depth = np.asarray(gt_depth, dtype=np.float32)
    if gt_depth.ndim != 2 or np.asarray(pred_disp).ndim != 2:
        raise ValueError(f"need 2-D maps, got gt {gt_depth.shape} and prediction {np.shape(pred_disp)}")
    height, width = gt_depth.shape
    pred_depth = 1.0 / cv2.resize(np.asarray(pred_disp, dtype=np.float32), (width, height))
    return evaluate_depth_map(gt_depth, pred_depth, min_depth, max_depth, median_scaling, scale_factor)


def evaluate_depth_map(gt_depth: np.ndarray, pred_depth: np.ndarray, min_depth: float = 1e-3,
                       max_depth: float = 150.0, median_scaling: bool = True, scale_factor: float = 1.0) -> tuple:
    """Errors of a predicted depth map (H,W) (e.g. what depth_node publishes, NaN invalid) against
    ground truth (H,W) of the same size: mask (ground truth in range, prediction finite), times
    `scale_factor`, median scaling when asked, clip. Returns (errors dict, ratio; 1.0 without scaling)."""
    gt_depth = np.asarray(gt_depth, dtype=np.float32)
    pred_depth = np.asarray(pred_depth, dtype=np.float32)
    if gt_depth.shape != pred_depth.shape:
        raise ValueError(f"ground truth {gt_depth.shape} and prediction {pred_depth.shape} differ in size")
    with np.errstate(invalid="ignore"):
        mask = (gt_depth > min_depth) & (gt_depth < max_depth) & np.isfinite(pred_depth)
    if not mask.any():
        raise ValueError(f"no ground-truth pixel inside ({min_depth}, {max_depth})")
    gt = gt_depth[mask]
    pred = pred_depth[mask] * scale_factor
    ratio = 1.0
    if median_scaling:
        ratio = float(np.median(gt) / np.median(pred))
        pred = pred * ratio
    pred = np.clip(pred, min_depth, max_depth)
    return compute_depth_errors(gt, pred), ratio


def valid_depths(gt_depth: np.ndarray, pred_disp: np.ndarray, min_depth: float, max_depth: float) -> tuple:
    """(true, predicted) depths (N,) float64 of the pixels whose ground truth (H,W) lies in (min_depth,
    max_depth); the prediction is 1 / the scaled disparity (h,w), resized to (H,W), in model units."""
    gt_depth = np.asarray(gt_depth, dtype=np.float32)
    height, width = gt_depth.shape
    pred = 1.0 / cv2.resize(np.asarray(pred_disp, dtype=np.float32), (width, height))
    with np.errstate(invalid="ignore"):
        mask = (gt_depth > min_depth) & (gt_depth < max_depth)
    return gt_depth[mask].astype(np.float64), pred[mask].astype(np.float64)


def collapse_diagnostics(gt_depth: np.ndarray, pred_disp: np.ndarray, min_depth: float = 1e-3,
                         max_depth: float = 150.0) -> dict:
    """What tells a learnt depth from a collapse to a constant, for one frame.

    floor_abs_rel: Abs Rel of the best constant depth after median scaling (the frame's median
    ground truth everywhere); correlation: Pearson's r between predicted and true depth over the
    valid pixels (0 for a constant prediction). Inputs as `evaluate_depth_image`.
    """
    gt, pred = valid_depths(gt_depth, pred_disp, min_depth, max_depth)
    floor = float(np.mean(np.abs(gt - np.median(gt)) / gt))
    spread = gt.std() * pred.std()
    correlation = float(np.mean((gt - gt.mean()) * (pred - pred.mean())) / spread) if spread > 0 else 0.0
    return {"floor_abs_rel": floor, "correlation": correlation}


def range_saturation(gt_depth: np.ndarray, pred_disp: np.ndarray, model_min_depth: float, model_max_depth: float,
                     min_depth: float = 1e-3, max_depth: float = 150.0) -> dict:
    """The share of one frame's valid pixels whose prediction sits at an end of the model's depth range.

    range_saturation_near / _far: `monopcc.geometry.saturated_shares` of the predicted depth against
    `model_min_depth` / `model_max_depth` (model units, the bounds of `disp_to_depth`). Valid pixels as
    `collapse_diagnostics`; pred_disp (h,w) the scaled disparity, resized to (H,W).
    """
    _, pred = valid_depths(gt_depth, pred_disp, min_depth, max_depth)
    near, far = saturated_shares(pred, model_min_depth, model_max_depth) if pred.size else (0.0, 0.0)
    return {"range_saturation_near": near, "range_saturation_far": far}


def local_motions(odom_T_cam: np.ndarray) -> np.ndarray:
    """Camera poses (N,4,4) in a fixed frame -> the motion between neighbours (N−1,4,4), entry i =
    inv(odom_T_cam_i) @ odom_T_cam_{i+1}: the pose of frame i+1 in frame i's camera (what
    `accumulate_local_poses` chains back)."""
    odom_T_cam = np.asarray(odom_T_cam, dtype=np.float64)
    return np.linalg.inv(odom_T_cam[:-1]) @ odom_T_cam[1:]


def accumulate_local_poses(local_poses: np.ndarray) -> tuple:
    """Chain local 4×4 motions (N,4,4) from the identity: positions (N+1,3), rotations (N+1,3,3)."""
    pose = np.eye(4)
    xyzs, rotations = [pose[:3, 3].copy()], [pose[:3, :3].copy()]
    for local in np.asarray(local_poses, dtype=np.float64):
        pose = pose @ local
        xyzs.append(pose[:3, 3].copy())
        rotations.append(pose[:3, :3].copy())
    return np.array(xyzs), np.array(rotations)


def compute_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """Absolute trajectory error of a snippet (N,3): align the first positions, fit one scale by
    least squares, then sqrt(sum of squared errors) / N (the SfMLearner definition)."""
    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64) + (gt_xyz[0] - pred_xyz[0])
    scale = np.sum(gt_xyz * pred_xyz) / np.sum(pred_xyz ** 2)
    return float(np.sqrt(np.sum((pred_xyz * scale - gt_xyz) ** 2)) / gt_xyz.shape[0])


def compute_re(gt_rotations: np.ndarray, pred_rotations: np.ndarray) -> float:
    """Mean rotation error (rad) of a snippet (N,3,3): the angle of gt·pred⁻¹ from atan2(sin, cos)."""
    total = 0.0
    for gt, pred in zip(np.asarray(gt_rotations), np.asarray(pred_rotations)):
        residual = gt @ np.linalg.inv(pred)
        sin = np.linalg.norm([residual[0, 1] - residual[1, 0], residual[1, 2] - residual[2, 1],
                              residual[0, 2] - residual[2, 0]])
        total += np.arctan2(sin, np.trace(residual) - 1)
    return float(total / len(gt_rotations))


def evaluate_pose_snippets(gt_local_poses: np.ndarray, pred_local_poses: np.ndarray,
                           track_length: int = TRACK_LENGTH) -> tuple:
    """ATE and RE for every snippet of `track_length` frames, as the official evaluation runs them.

    gt/pred local poses (N,4,4): motion from frame i to i+1. Snippet i chains poses i..i+track_length−2;
    the last snippets are shorter (the official loop runs i = 0..N−2). Returns (ates, res) arrays.
    """
    gt_local_poses = np.asarray(gt_local_poses, dtype=np.float64)
    pred_local_poses = np.asarray(pred_local_poses, dtype=np.float64)
    if gt_local_poses.shape != pred_local_poses.shape or gt_local_poses.shape[1:] != (4, 4):
        raise ValueError(f"need matching (N,4,4) poses, got {gt_local_poses.shape} and {pred_local_poses.shape}")
    ates, res = [], []
    for i in range(len(gt_local_poses) - 1):
        gt_xyz, gt_rotations = accumulate_local_poses(gt_local_poses[i:i + track_length - 1])
        pred_xyz, pred_rotations = accumulate_local_poses(pred_local_poses[i:i + track_length - 1])
        ates.append(compute_ate(gt_xyz, pred_xyz))
        res.append(compute_re(gt_rotations, pred_rotations))
    return np.array(ates), np.array(res)


def path_length_ratios(gt_local_poses: np.ndarray, pred_local_poses: np.ndarray,
                       track_length: int = TRACK_LENGTH) -> np.ndarray:
    """Predicted ÷ true distance travelled over each snippet of `evaluate_pose_snippets` (same loop): the
    odometry's scale, 1 where its translation is metric. Snippets whose true path is zero are left out.

    gt/pred local poses (N,4,4), translations in the same unit (metres for a metric model).
    """
    gt_steps = np.linalg.norm(np.asarray(gt_local_poses, dtype=np.float64)[:, :3, 3], axis=1)
    pred_steps = np.linalg.norm(np.asarray(pred_local_poses, dtype=np.float64)[:, :3, 3], axis=1)
    if gt_steps.shape != pred_steps.shape:
        raise ValueError(f"need matching (N,4,4) poses, got {np.shape(gt_local_poses)} and "
                         f"{np.shape(pred_local_poses)}")
    ratios = []
    for i in range(len(gt_steps) - 1):
        true_path = gt_steps[i:i + track_length - 1].sum()
        if true_path > 0:
            ratios.append(pred_steps[i:i + track_length - 1].sum() / true_path)
    return np.array(ratios)
