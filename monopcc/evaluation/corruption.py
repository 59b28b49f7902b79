"""The image corruptions of the robustness benchmark: brightness, contrast and darkening at severities
1..5, and the paper's "global" and "global+local" brightness perturbations."""
from __future__ import annotations

import cv2
import numpy as np

from monopcc.data.synthetic import perturb_brightness

# Robustness corruptions of the test images, by severity 1..5 (the paper's perturbations have one level).
# brightness: the SCARED-C recipe (lofrienger/EndoDepthBenchmark), HSV V + c; contrast: (x − mean)·f + mean;
# darkening (this project's): HSV V × d, an under-exposed endoscope.
CORRUPTION_LEVELS = {
    "brightness": (0.1, 0.2, 0.3, 0.4, 0.5),
    "contrast": (0.4, 0.3, 0.2, 0.1, 0.05),
    "darkening": (0.7, 0.55, 0.4, 0.3, 0.2),
    "global": (None,),
    "global+local": (None,),
}


def corrupt(image: np.ndarray, kind: str, severity: int, rng: np.random.Generator) -> np.ndarray:
    """`image` (H,W,3) uint8 RGB under corruption `kind` at `severity` (1..5; 1 for the paper's
    "global" and "global+local" perturbations, whose draws come from `rng`)."""
    if kind not in CORRUPTION_LEVELS:
        raise ValueError(f"unknown corruption {kind!r}; choose one of {', '.join(CORRUPTION_LEVELS)}")
    levels = CORRUPTION_LEVELS[kind]
    if not 1 <= severity <= len(levels):
        raise ValueError(f"corruption {kind} has severities 1..{len(levels)}, got {severity}")
    if kind in ("global", "global+local"):
        return perturb_brightness(image, kind, rng)
    level = levels[severity - 1]
    if kind == "contrast":
        x = image.astype(np.float32)
        return np.clip((x - x.mean()) * level + x.mean(), 0, 255).round().astype(np.uint8)
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 2] = np.clip(hsv[..., 2] + 255 * level if kind == "brightness" else hsv[..., 2] * level, 0, 255)
    return cv2.cvtColor(hsv.round().astype(np.uint8), cv2.COLOR_HSV2RGB)


def corruption_list(names) -> list[tuple[str, int]]:
    """(kind, severity) for every severity of each named corruption ("all": every kind)."""
    kinds = list(CORRUPTION_LEVELS) if "all" in names else list(names)
    for kind in kinds:
        if kind not in CORRUPTION_LEVELS:
            raise ValueError(f"unknown corruption {kind!r}; choose from all, {', '.join(CORRUPTION_LEVELS)}")
    return [(kind, s) for kind in kinds for s in range(1, len(CORRUPTION_LEVELS[kind]) + 1)]
