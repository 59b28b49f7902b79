"""Field-of-view masks: the part of the sensor an endoscope's optics light up.

Endoscopes image a circle, an octagon or a rounded rectangle inside a black frame. Pixels outside it carry no
scene: the losses, the two-view geometry, the evaluation and depth_node leave them out. A mask is `(H, W)` bool,
True inside. It is detected from a recording (the dark border that stays dark in every frame) or read from an
image file (non-zero inside), and drawn for renders (`shape_mask`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

SHAPES = ("full", "circle", "octagon", "rounded")
MASK_FILE = "fov_mask.png"  # a recording's mask, kept in its bag folder (monopcc-sfm writes it there)
DARK_LEVEL = 12  # grey level at and below which a pixel of every frame counts as the black frame


class FieldOfViewError(ValueError):
    """A mask that cannot be found or read; the message says why."""


def detect_mask(frames: Iterable[np.ndarray], dark: int = DARK_LEVEL, erode_px: int = 2) -> np.ndarray:
    """The field of view of a recording: (H, W) bool, True where any of `frames` ((H, W, 3) uint8 RGB, or
    (H, W)) is brighter than `dark`, as the one largest region with its holes filled (dark tissue inside the
    view stays in), shrunk by `erode_px` px (the view's soft edge). All True where no border is dark."""
    brightest = None
    for frame in frames:
        grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if frame.ndim == 3 else frame
        if brightest is not None and grey.shape != brightest.shape:
            raise FieldOfViewError(f"frames of different sizes: {brightest.shape[::-1]} and {grey.shape[::-1]}")
        brightest = grey.copy() if brightest is None else np.maximum(brightest, grey)
    if brightest is None:
        raise FieldOfViewError("no frames to find the field of view in")
    lit = (brightest > dark).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(lit, connectivity=8)
    if count <= 1:
        raise FieldOfViewError(f"every pixel of every frame is at or below grey level {dark}: no field of view")
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = (labels == largest).astype(np.uint8)
    border = np.pad(1 - region, 1, constant_values=1)
    cv2.floodFill(border, np.zeros((border.shape[0] + 2, border.shape[1] + 2), np.uint8), (0, 0), 2)  # the frame
    mask = border[1:-1, 1:-1] != 2
    if erode_px > 0 and not mask.all():
        mask = cv2.erode(mask.astype(np.uint8), np.ones((2 * erode_px + 1,) * 2, np.uint8),
                         borderType=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)
    return mask


def recording_mask(bag: str | Path, frames: Iterable[np.ndarray], given: str | Path | None = "auto"
                   ) -> np.ndarray | None:
    """The field of view of one recording: None where `given` is None or "none"; with "auto" its bag folder's
    `MASK_FILE` where there is one, else `detect_mask(frames)`; else the mask image `given`. At the frames' size."""
    if given is None or str(given) == "none":
        return None
    frames = list(frames)
    size = (frames[0].shape[1], frames[0].shape[0]) if frames else None
    if str(given) != "auto":
        return read_mask(given, size)
    stored = Path(bag) / MASK_FILE
    return read_mask(stored, size) if stored.is_file() else detect_mask(frames)


def read_mask(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """A mask image file (non-zero inside) → (H, W) bool, resized (nearest) to `size` (width, height) if given."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FieldOfViewError(f"{path}: not a readable mask image")
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_NEAREST)
    mask = image > 127
    if not mask.any():
        raise FieldOfViewError(f"{path}: the mask is empty (no pixel above 127)")
    return mask


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """(H, W) bool → an 8-bit png, 255 inside."""
    if not cv2.imwrite(str(path), np.where(mask, 255, 0).astype(np.uint8)):
        raise FieldOfViewError(f"{path}: cannot write the mask")


def resized_mask(mask: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) bool mask → (height, width) bool, nearest neighbour: the same field of view at another size."""
    return cv2.resize(mask.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0


def shape_mask(shape: str, height: int, width: int, extent: float = 0.95) -> np.ndarray:
    """(H, W) bool mask of a field of view drawn as `shape` (`SHAPES`), centred; `extent` is its height ÷ the
    image's (a circle's diameter, an octagon's height across flats, a rounded rectangle's height)."""
    if shape not in SHAPES:
        raise ValueError(f"field of view must be one of {SHAPES}, got {shape!r}")
    if shape == "full":
        return np.ones((height, width), bool)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x, y = (u - (width - 1) / 2) / (extent * height / 2), (v - (height - 1) / 2) / (extent * height / 2)
    if shape == "circle":
        return x ** 2 + y ** 2 <= 1.0
    if shape == "octagon":
        return (np.abs(x) <= 1) & (np.abs(y) <= 1) & (np.abs(x) + np.abs(y) <= np.sqrt(2))
    half_width, corner = min(width / (extent * height), 1.3), 0.35  # rounded rectangle, wider than high
    dx, dy = np.maximum(np.abs(x) - (half_width - corner), 0), np.maximum(np.abs(y) - (1 - corner), 0)
    return (np.abs(x) <= half_width) & (np.abs(y) <= 1) & (dx ** 2 + dy ** 2 <= corner ** 2)
