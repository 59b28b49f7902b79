"""Running a trained DepthNet/PoseNet over frames for evaluation: what the trainer's validation and
`training/evaluate.py` share. The metrics themselves are `monopcc.metrics`."""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from monopcc.geometry import disp_to_depth
from monopcc.metrics import DEPTH_ERROR_NAMES, collapse_diagnostics, evaluate_depth_image

DIAGNOSTIC_NAMES = ("floor_abs_rel", "correlation")
from monopcc.networks import pose_target_to_source


@torch.no_grad()
def predict_disparity(depth_net: nn.Module, images: torch.Tensor, min_depth: float, max_depth: float) -> np.ndarray:
    """Scaled disparity at full network resolution: images (B,3,H,W) in [0,1] -> (B,H,W) float32.

    Depth in model units is 1/disparity (`disp_to_depth`); the net is put in eval mode and restored.
    """
    was_training = depth_net.training
    depth_net.eval()
    try:
        disp = depth_net(images)[0]
    finally:
        depth_net.train(was_training)
    scaled_disp, _ = disp_to_depth(disp.float(), min_depth, max_depth)
    return scaled_disp[:, 0].cpu().numpy()


@torch.no_grad()
def predict_local_poses(pose_net: nn.Module, frames: torch.Tensor) -> np.ndarray:
    """Motion between consecutive frames (N,3,H,W) -> (N−1,4,4) float64, entry i = T_{i+1→i}: the pose of
    frame i+1 in frame i's camera, as `inv(odom_T_cam_i) @ odom_T_cam_{i+1}` (what
    `metrics.evaluate_pose_snippets` chains)."""
    was_training = pose_net.training
    pose_net.eval()
    try:
        T_target_to_source = pose_target_to_source(pose_net, frames[1:], frames[:-1], -1)
    finally:
        pose_net.train(was_training)
    return T_target_to_source.double().cpu().numpy()


def summarise(rows: list[dict]) -> dict:
    """Mean of each depth error (and collapse diagnostic) over frames, plus the frame count and the median
    median-scaling ratio."""
    out = {name: float(np.mean([r[name] for r in rows])) for name in DEPTH_ERROR_NAMES + DIAGNOSTIC_NAMES
           if all(name in r for r in rows)}
    out["frames"] = len(rows)
    out["median_ratio"] = float(np.median([r["ratio"] for r in rows]))
    return out


def evaluate_depth(depth_net: nn.Module, dataset, min_depth: float, max_depth: float, gt_min_depth: float,
                   gt_max_depth: float, max_frames: int = 64, batch_size: int = 8,
                   device: str | torch.device = "cpu") -> dict | None:
    """Median-scaled depth errors on up to `max_frames` evenly spaced items of a dataset whose items carry
    `depth_gt` (1,H,W) metres; None when it has none. Returns `summarise` of the per-frame rows."""
    if len(dataset) == 0 or "depth_gt" not in dataset[0]:
        return None
    indices = np.unique(np.linspace(0, len(dataset) - 1, min(max_frames, len(dataset))).round().astype(int))
    rows = []
    for start in range(0, len(indices), batch_size):
        items = [dataset[int(i)] for i in indices[start:start + batch_size]]
        images = torch.stack([item["frames"][0] for item in items]).to(device)
        for item, disp in zip(items, predict_disparity(depth_net, images, min_depth, max_depth)):
            gt = item["depth_gt"][0].numpy()
            errors, ratio = evaluate_depth_image(gt, disp, gt_min_depth, gt_max_depth)
            rows.append({**errors, **collapse_diagnostics(gt, disp, gt_min_depth, gt_max_depth), "ratio": ratio})
    return summarise(rows)
