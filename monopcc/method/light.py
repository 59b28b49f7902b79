"""The endoscope's light as a cue to depth: it rides on the camera, so the irradiance of a wall point falls with the
square of its distance and with the cosine of its incidence.

For a point light at the camera centre and a Lambertian wall of albedo ρ, the image at a pixel is

    I ∝ ρ · cos θ · S(α) / d^k

with d = ‖X‖ the distance of the wall point X, θ the angle between the wall's normal and the direction to the
light (−X / d), S(α) the light's spot profile over the angle α off the optical axis, and k = 2 (inverse square).
One function per factor, on a depth map and the intrinsics: `surface_points`, `surface_normals`,
`light_incidence`, `falloff`, `spot_profile`, and their product `predicted_shading`. `irradiance_disparity`
inverts the falloff alone (1/d ∝ √I): the baseline a learnt depth must beat on real video;
`monopcc.networks.efficientnet.falloff_log_disparity` is the same cue in log, which a DepthNet can predict a
residual over.

As self-supervision, `shading_loss` asks the depth for a shading that explains the image up to what one image
cannot tell apart: the albedo's texture (cells averaged over), the light's power and the exposure (a gain), the
camera's response (a power law, so a factor in log), and a radial spot profile or vignetting (a power of cos α):
each image's log grey level against log cos θ/d², both with a constant and log cos α regressed out.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from monopcc.geometry import backproject


def surface_points(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """depth (B,1,H,W), inv_K (B,4,4) → the wall points X (B,3,H,W) in the camera frame."""
    batch, _, height, width = depth.shape
    return backproject(depth, inv_K)[:, :3].reshape(batch, 3, height, width)


def surface_normals(points: torch.Tensor) -> torch.Tensor:
    """Unit normals (B,3,H,W) of the surface through `points` (B,3,H,W), from central differences (one-sided at
    the border), turned towards the camera."""
    padded = F.pad(points, (1, 1, 1, 1), mode="replicate")
    along_u = padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]
    along_v = padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]
    normals = F.normalize(torch.cross(along_u, along_v, dim=1), dim=1)
    facing = (normals * points).sum(dim=1, keepdim=True) > 0  # pointing away from the camera
    return torch.where(facing, -normals, normals)


def light_incidence(points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """cos θ (B,1,H,W) ≥ 0 between each normal (B,3,H,W) and the direction from its point (B,3,H,W) to the light
    at the camera centre."""
    return (normals * F.normalize(-points, dim=1)).sum(dim=1, keepdim=True).clamp_min(0.0)


def falloff(points: torch.Tensor, exponent: float = 2.0) -> torch.Tensor:
    """1 / d^exponent (B,1,H,W) at each point (B,3,H,W), d its distance from the light at the camera centre."""
    return points.norm(dim=1, keepdim=True).clamp_min(1e-9) ** -exponent


def spot_profile(points: torch.Tensor, spread: float = 0.0) -> torch.Tensor:
    """cos(α)^spread (B,1,H,W), α the angle of each point (B,3,H,W) off the optical axis: how a spot light's output
    narrows with angle (0: a uniform light)."""
    return (points[:, 2:3] / points.norm(dim=1, keepdim=True).clamp_min(1e-9)).clamp_min(0.0) ** spread


def predicted_shading(depth: torch.Tensor, inv_K: torch.Tensor, exponent: float = 2.0, spread: float = 0.0
                      ) -> torch.Tensor:
    """The image a wall of unit albedo at `depth` (B,1,H,W) gives under the light at the camera, up to a gain:
    cos θ · S(α) / d^exponent (B,1,H,W)."""
    points = surface_points(depth, inv_K)
    return light_incidence(points, surface_normals(points)) * spot_profile(points, spread) * falloff(points, exponent)


def irradiance_disparity(image: np.ndarray, blur_sigma: float = 4.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB → (H, W) float32 disparity ∝ 1/depth: the square root of the grey level in [0, 1]
    (the falloff alone, for a wall facing the light), blurred with a Gaussian of `blur_sigma` px against texture
    and noise, floored at 1e-3."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    if blur_sigma > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur_sigma)
    return np.sqrt(np.maximum(grey, 1e-6)).astype(np.float32).clip(1e-3)


def shading_loss(depth: torch.Tensor, image: torch.Tensor, inv_K: torch.Tensor, fov: torch.Tensor | None = None,
                 cell: int = 4, saturation: float = 0.98, darkness: float = 0.02) -> torch.Tensor:
    """1 − the partial correlation of log Ī and log S̄ given (1, log cos α), per image, averaged over the batch.

    Ī is the grey level and S̄ = `predicted_shading` of the depth on cells of `cell`×`cell` pixels (the wall
    points averaged over each cell, then normals across cells: the albedo's texture and the depth's pixel noise
    average out). A cell counts when all its pixels are inside the field of view `fov`, none is saturated in any
    channel (≥ `saturation`: a specular highlight) and its mean grey exceeds `darkness`. Invariant to a gain and
    a power of the image, and to a factor cos^k α over the angle α off the optical axis; 0 for images with fewer
    than 16 cells that count.

    depth (B,1,H,W) > 0, image (B,3,H,W) in [0, 1] (the unaugmented target), inv_K (B,4,4), fov (B,1,H,W) or None
    -> scalar."""
    batch = depth.shape[0]
    points = F.avg_pool2d(surface_points(depth, inv_K), cell)
    shading = light_incidence(points, surface_normals(points)) * falloff(points)
    grey = F.avg_pool2d(image.mean(dim=1, keepdim=True), cell)
    valid = (grey > darkness) & (F.max_pool2d(image.amax(dim=1, keepdim=True), cell) < saturation) & (shading > 0)
    if fov is not None:
        valid &= -F.max_pool2d(-fov, cell) > 0.5
    weights = valid.flatten(1).float()                                                        # (B,N)
    off_axis = (points[:, 2:3] / points.norm(dim=1, keepdim=True).clamp_min(1e-9)).clamp_min(1e-6).log()
    nuisance = torch.stack([torch.ones_like(weights), off_axis.flatten(1).detach()], dim=2)   # (B,N,2)
    wanted = torch.stack([grey.clamp_min(1e-6).log().flatten(1),
                          shading.clamp_min(1e-12).log().flatten(1)], dim=2)                  # (B,N,2)
    gram = nuisance.transpose(1, 2) @ (weights[..., None] * nuisance) + 1e-6 * torch.eye(2)
    fitted = nuisance @ torch.linalg.solve(gram, nuisance.transpose(1, 2) @ (weights[..., None] * wanted))
    residual = (wanted - fitted) * weights[..., None]
    grey_r, shading_r = residual.unbind(2)
    correlation = (grey_r * shading_r).sum(1) / (grey_r.norm(dim=1) * shading_r.norm(dim=1)).clamp_min(1e-9)
    counts = weights.sum(1) >= 16
    if not counts.any():
        return depth.sum() * 0.0
    return (1.0 - correlation[counts]).sum() / batch
