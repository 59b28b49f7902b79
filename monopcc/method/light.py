"""The endoscope's light as a cue to depth: it rides on the camera, so the irradiance of a wall point falls with the
square of its distance (and with the cosine of its incidence).

`irradiance_disparity` inverts that falloff alone: for a light at the camera and a wall facing it, I ∝ ρ / d², so
1/d ∝ √I up to the albedo ρ. It needs no training, which makes it the baseline a learnt depth must beat on real
video (benchmarks/real_video.py).
"""
from __future__ import annotations

import cv2
import numpy as np


def irradiance_disparity(image: np.ndarray, blur_sigma: float = 4.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB → (H, W) float32 disparity ∝ 1/depth: the square root of the luminance (CIE L* not;
    linear grey in [0, 1]), blurred with a Gaussian of `blur_sigma` px against texture and noise, floored at 1e-3."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    if blur_sigma > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur_sigma)
    return np.sqrt(np.maximum(grey, 1e-6)).astype(np.float32).clip(1e-3)
