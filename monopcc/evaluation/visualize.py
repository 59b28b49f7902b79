"""Colour previews of depth and error maps (what RViz, the demo and `predict` show a person)."""
from __future__ import annotations

import cv2
import numpy as np


def colorize_depth(depth: np.ndarray, min_depth: float | None = None, max_depth: float | None = None,
                   colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """`(H, W)` depth (any unit, NaN invalid) → `(H, W, 3)` uint8 BGR, near bright, far dark, invalid black.

    Colours run linearly in inverse depth between `min_depth` and `max_depth` (by default the 2nd and 98th
    percentiles of the valid pixels), which spreads the near field the way disparity maps are usually shown.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"colorize_depth needs an (H, W) array, got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    if min_depth is None or max_depth is None:
        low, high = np.percentile(depth[valid], (2.0, 98.0))
        min_depth = low if min_depth is None else min_depth
        max_depth = high if max_depth is None else max_depth
    near, far = 1.0 / max(float(min_depth), 1e-6), 1.0 / max(float(max_depth), 1e-6)
    span = max(near - far, 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        level = (1.0 / depth - far) / span
    level = np.clip(np.nan_to_num(level, nan=0.0), 0.0, 1.0)
    colored = cv2.applyColorMap((level * 255.0).astype(np.uint8), colormap)
    colored[~valid] = 0
    return colored


def colorize_error(error: np.ndarray, max_error: float) -> np.ndarray:
    """`(H, W)` non-negative error (NaN where unknown) → `(H, W, 3)` uint8 BGR, 0 blue … `max_error` red."""
    error = np.asarray(error, dtype=np.float32)
    known = np.isfinite(error)
    level = np.clip(np.nan_to_num(error / max(float(max_error), 1e-12), nan=0.0), 0.0, 1.0)
    colored = cv2.applyColorMap((level * 255.0).astype(np.uint8), cv2.COLORMAP_JET)
    colored[~known] = 0
    return colored


def overlay_points(background: np.ndarray, points: np.ndarray, colours: np.ndarray, radius: int = 2) -> np.ndarray:
    """`(H, W, 3)` uint8 BGR `background` with a dot per point: `points (N, 2)` (u, v) px, `colours (N, 3)` uint8 BGR,
    each ringed in black so that it stands out on any colour."""
    out = background.copy()
    for (u, v), colour in zip(np.rint(points).astype(int), colours):
        cv2.circle(out, (int(u), int(v)), radius + 1, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(out, (int(u), int(v)), radius, tuple(int(c) for c in colour), -1, cv2.LINE_AA)
    return out


def sparse_truth_panel(pred: np.ndarray, gt: np.ndarray, low: float, high: float, max_error: float = 0.5
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Pictures of a prediction against sparse truth (structure from motion), both `(H, W)` depth, gt NaN or 0 where
    no point: (the prediction with each point drawn in the colour of its true depth, same scale: a point that
    stands out from its surroundings is a depth the prediction misses; the per-point Abs Rel as dots,
    `colorize_error` colours, over the dimmed prediction)."""
    valid = np.isfinite(gt) & (gt > 0)
    v, u = np.nonzero(valid)
    coloured = colorize_depth(pred, low, high)
    truth = colorize_depth(np.where(valid, gt, np.nan), low, high)[v, u]
    error = colorize_error((np.abs(pred - gt) / np.where(valid, gt, 1.0))[v, u][None], max_error)[0]
    points = np.stack([u, v], 1)
    return overlay_points(coloured, points, truth), overlay_points(coloured // 3, points, error)
