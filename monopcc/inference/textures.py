"""Smooth random textures as camera frames: what an engine warms up and checks parity on, and what int8 is
calibrated on, without a camera or a recording."""
from __future__ import annotations

import cv2
import numpy as np


def warmup_frames(height: int, width: int, count: int = 2, seed: int = 0) -> list[np.ndarray]:
    """`count` smooth random uint8 RGB textures (H,W,3), shifted a little from frame to frame."""
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 256, (height // 8 + 2, width // 8 + 2, 3), dtype=np.uint8),
                      (width + 8 * count, height), interpolation=cv2.INTER_CUBIC)
    return [np.ascontiguousarray(base[:, 8 * i: 8 * i + width]) for i in range(count)]
