"""Training-time image augmentation as Monodepth2-style trainers do it: one draw per item, applied to all frames.

Images are `(H, W, 3)` float32 RGB in [0, 1]; the draws use torch's RNG, which a DataLoader seeds per worker.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .fov import SHAPES, resized_mask, shape_mask


@dataclass(frozen=True)
class ColourJitter:
    """Factors for brightness (a gain), contrast and saturation (× around 1), a hue shift (fraction of a turn) and
    a gamma (the image to that power: another camera response)."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    gamma: float = 1.0

    @classmethod
    def draw(cls, brightness: float = 0.2, contrast: float = 0.2, saturation: float = 0.2, hue: float = 0.1,
             gamma: float = 0.0) -> "ColourJitter":
        """Uniform draws in [1 − b, 1 + b], [1 − c, 1 + c], [1 − s, 1 + s] and [−hue, hue]; the gamma log-uniform
        in [1 / (1 + gamma), 1 + gamma]. Brightness and contrast 0.8 and gamma 1 cover a 5× gain, a 5× loss of
        contrast and responses from √ to square: the training's photometric robustness (docs/training.md)."""
        u = torch.rand(5).tolist()
        return cls(1 + brightness * (2 * u[0] - 1), 1 + contrast * (2 * u[1] - 1),
                   1 + saturation * (2 * u[2] - 1), hue * (2 * u[3] - 1), float((1 + gamma) ** (2 * u[4] - 1)))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """Jitter one `(H, W, 3)` float32 image in [0, 1]."""
        out = image ** np.float32(self.gamma) if self.gamma != 1.0 else image
        out = np.clip(out * self.brightness, 0, 1)
        gray = out @ np.array([0.299, 0.587, 0.114], np.float32)
        out = np.clip((out - gray.mean()) * self.contrast + gray.mean(), 0, 1)
        gray = (out @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
        out = np.clip(gray + (out - gray) * self.saturation, 0, 1).astype(np.float32)
        if self.hue:
            hsv = cv2.cvtColor(np.ascontiguousarray(out), cv2.COLOR_RGB2HSV)
            hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * self.hue, 360.0)
            out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        return out


def random_field_of_view(height: int, width: int) -> np.ndarray:
    """(H, W) bool: an endoscope's field of view drawn for one training item, so that the networks learn that a
    black frame is no dark lumen. The shape uniform over `SHAPES` but "full", its height ÷ the image's uniform in
    [0.8, 1.25] (above 1 the sensor crops it), stretched across by a factor in [0.8, 1.4] (a sensor's aspect
    resized to the network's) and moved off-centre by up to 5 % of the image each way."""
    u = torch.rand(5).tolist()
    shapes = [shape for shape in SHAPES if shape != "full"]
    shape = shapes[min(int(u[0] * len(shapes)), len(shapes) - 1)]
    stretch = 0.8 + 0.6 * u[2]
    drawn = shape_mask(shape, height, max(1, round(width / stretch)), 0.8 + 0.45 * u[1])
    mask = resized_mask(drawn, height, width).astype(np.uint8)
    shift = np.float32([[1, 0, 0.05 * width * (2 * u[3] - 1)], [0, 1, 0.05 * height * (2 * u[4] - 1)]])
    return cv2.warpAffine(mask, shift, (width, height), flags=cv2.INTER_NEAREST) > 0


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
