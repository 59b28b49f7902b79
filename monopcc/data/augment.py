"""Training-time image augmentation as Monodepth2-style trainers do it: one draw per item, applied to all frames.

Images are `(H, W, 3)` float32 RGB in [0, 1]; the draws use torch's RNG, which a DataLoader seeds per worker.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch


@dataclass(frozen=True)
class ColourJitter:
    """Factors for brightness, contrast and saturation (× around 1) and a hue shift (fraction of a turn)."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0

    @classmethod
    def draw(cls, brightness: float = 0.2, contrast: float = 0.2, saturation: float = 0.2, hue: float = 0.1
             ) -> "ColourJitter":
        """Uniform draws in [1 − b, 1 + b], [1 − c, 1 + c], [1 − s, 1 + s] and [−hue, hue]."""
        u = torch.rand(4).tolist()
        return cls(1 + brightness * (2 * u[0] - 1), 1 + contrast * (2 * u[1] - 1),
                   1 + saturation * (2 * u[2] - 1), hue * (2 * u[3] - 1))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """Jitter one `(H, W, 3)` float32 image in [0, 1]."""
        out = np.clip(image * self.brightness, 0, 1)
        gray = out @ np.array([0.299, 0.587, 0.114], np.float32)
        out = np.clip((out - gray.mean()) * self.contrast + gray.mean(), 0, 1)
        gray = (out @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
        out = np.clip(gray + (out - gray) * self.saturation, 0, 1).astype(np.float32)
        if self.hue:
            hsv = cv2.cvtColor(np.ascontiguousarray(out), cv2.COLOR_RGB2HSV)
            hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * self.hue, 360.0)
            out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        return out


def flip_intrinsics(K: torch.Tensor, width: int) -> torch.Tensor:
    """K (…, 4, 4) for the horizontally mirrored image: cx → (W − 1) − cx, pixel centres at integers."""
    K = K.clone()
    K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K


def flip_pose(T: torch.Tensor) -> torch.Tensor:
    """A pose or motion (…, 4, 4) seen in a mirrored world, S·T·S with S = diag(−1, 1, 1, 1): what a flipped
    image implies (for a motion inv(P_s)·P_t of two poses, the motion of the two flipped poses)."""
    S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=T.dtype))
    return S @ T @ S
