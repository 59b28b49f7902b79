"""Procedural endoscopy sequences with exact ground truth: a camera flying through a colon-like tube.

The tube wall is the zero set of `TubeField.implicit` (positive inside): a centreline that bends in x and y as
world z grows, a radius that varies along the tube, semilunar haustral folds and small bumps. A mucosa
texture (pink noise at several scales, vessel networks, blotches) is fixed to the wall in tube coordinates
(z, θ). The endoscope's own point light sits at the camera: Lambertian shading with inverse-square
falloff, a Blinn–Phong specular term, vignetting and sensor noise make brightness change strongly from
frame to frame, as in real endoscopy. Rays are cast for all pixels at once (sphere tracing with a
Lipschitz bound, then bisection), so the depth is that of the tabulated wall to ~1 µm.

Ground truth per frame: z-depth in metres (NaN where no wall is hit within `max_depth`, REP 118) and the
camera pose `odom_T_cam` (optical frame, `odom` = the first camera pose). The MonoPCC brightness
perturbations (`global`, `global+local`) change the image only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import cv2
import numpy as np

from ..geometry import SCARED_K_NORMALISED
from .fov import SHAPES as FIELD_OF_VIEW_SHAPES, shape_mask

PERTURBATIONS = ("none", "global", "global+local")
SCENE_QUANTUM = 0.25  # metres: tube lengths are rounded up to a multiple of this


@dataclass(frozen=True)
class SyntheticConfig:
    """What to render. Lengths in metres, `K_normalised` as fx/W, fy/H, cx/W, cy/H (default: SCARED's)."""

    width: int = 320
    height: int = 256
    frames: int = 300
    fps: float = 30.0
    seed: int = 0
    K_normalised: tuple = SCARED_K_NORMALISED
    perturbation: str = "none"
    max_depth: float = 0.15
    radius: float = 0.018
    speed: float = 0.02
    noise_std: float = 0.008
    exposure_variation: float = 0.4
    # Appearance and shape (defaults: the sample bag's scene); `random_config` draws them per sequence.
    bend: float = 1.0             # × the tube's bend amplitude
    fold_spacing: float = 1.0     # × the haustral fold period
    fold_height: float = 1.0      # × the fold depth
    texture_colour: tuple = (0.80, 0.42, 0.34)  # mucosa base albedo (linear RGB)
    vessel_strength: float = 1.0  # × the opacity of the vessel networks
    texture_contrast: float = 1.0  # × the amplitude of the albedo's noise
    light_power: float = 1.6      # × radius² · exposure gain: the point light at the camera
    falloff: float = 2.0          # light ∝ 1 / distance^falloff (2: inverse square)
    specular: float = 0.25
    shininess: float = 40.0
    vignetting: float = 0.45
    fov_shape: str = "full"       # the optics' field of view in a black frame (`monopcc.data.fov.SHAPES`)
    fov_extent: float = 0.95      # its height ÷ the image's (`monopcc.data.fov.shape_mask`)
    # The camera and the wet tissue (`APPEARANCE_RANGES`; the defaults leave them out):
    wetness: float = 0.0          # patches of wet mucosa fixed to the wall, up to (1 + 3·wetness) × the specular
    mucus: float = 0.0            # opacity of pale glossy mucus strands on the wall
    response_gamma: float = 2.2   # the camera's response: image = radiance^(1/response_gamma)
    white_balance: tuple = (1.0, 1.0, 1.0)  # per-channel gains of the light's colour and the sensor
    motion_blur: float = 0.0      # px: the longest blur along a direction drawn per frame (hand-held motion)
    jpeg_quality: int = 0         # the recording's JPEG compression (0: none)
    start_stamp_ns: int = 1_700_000_000_000_000_000

    def __post_init__(self):
        if self.perturbation not in PERTURBATIONS:
            raise ValueError(f"perturbation must be one of {PERTURBATIONS}, got {self.perturbation!r}")
        if self.width <= 0 or self.height <= 0 or self.frames <= 0 or self.fps <= 0:
            raise ValueError(f"width, height, frames and fps must be positive: {self}")
        if self.fov_shape not in FIELD_OF_VIEW_SHAPES or not 0.2 <= self.fov_extent <= 1.5:
            raise ValueError(f"fov_shape must be one of {FIELD_OF_VIEW_SHAPES} and fov_extent in [0.2, 1.5], got "
                             f"{self.fov_shape!r}, {self.fov_extent}")
        if not (self.wetness >= 0 and 0 <= self.mucus <= 1 and self.response_gamma > 0 and self.motion_blur >= 0
                and len(self.white_balance) == 3 and min(self.white_balance) > 0
                and (self.jpeg_quality == 0 or 1 <= self.jpeg_quality <= 100)):
            raise ValueError("wetness ≥ 0, mucus in [0, 1], response_gamma > 0, motion_blur ≥ 0, three positive "
                             f"white_balance gains and jpeg_quality 0 or 1..100 needed: {self}")

    @property
    def K(self) -> np.ndarray:
        """Pixel intrinsics (3, 3) at (height, width)."""
        K = np.array(self.K_normalised, dtype=np.float64)
        K[0] *= self.width
        K[1] *= self.height
        return K


class Frame(NamedTuple):
    """One rendered frame: `image (H, W, 3)` uint8 RGB, `depth (H, W)` float32 m, `odom_T_cam (4, 4)`, `K (3, 3)`."""

    image: np.ndarray
    depth: np.ndarray
    odom_T_cam: np.ndarray
    K: np.ndarray
    stamp_ns: int


# ------------------------------------------------------------------------------------------------ tube
@dataclass
class Tube:
    """A bent tube with haustral folds, defined analytically in tube coordinates (z, θ).

    Cross-sections are the planes of constant world z; θ = atan2(y − c_y(z), x − c_x(z)).
    """

    bend: np.ndarray          # (2, 3, 3): per axis x/y, three (amplitude, wavenumber, phase)
    radius: float
    swell: np.ndarray         # (2, 3): (relative amplitude, wavenumber, phase)
    fold_period: float
    fold_width: float
    fold_depth: float
    fold_phase: np.ndarray    # (3,): wobble of fold spacing (amplitude, wavenumber) and taenia phase
    bump_map: np.ndarray      # (n_θ, n_z) float32 metres: small random bumps on the grid below
    bump_z0: float
    bump_dz: float

    def centreline(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c_x(z), c_y(z)) in metres."""
        cx = sum(a * np.sin(k * z + p) for a, k, p in self.bend[0].tolist())
        cy = sum(a * np.sin(k * z + p) for a, k, p in self.bend[1].tolist())
        return cx, cy

    def wall_radius(self, z: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Distance from the centreline to the wall at (z, θ), metres."""
        swell = 1.0 + sum(a * np.sin(k * z + p) for a, k, p in self.swell.tolist())
        wobble_a, wobble_k, taenia = self.fold_phase.tolist()
        phase = z / self.fold_period + wobble_a * np.sin(wobble_k * z)
        offset = (phase - np.round(phase)) * self.fold_period
        semilunar = 0.55 + 0.45 * np.cos(3.0 * theta + taenia + 2.0 * np.round(phase))
        folds = self.fold_depth * semilunar * np.exp(-0.5 * (offset / self.fold_width) ** 2)
        bumps = _remap_points(self.bump_map, (z - self.bump_z0) / self.bump_dz,
                              np.mod(theta, 2 * np.pi) * (self.bump_map.shape[0] / (2 * np.pi)), cv2.INTER_CUBIC)
        # at least a tenth of the radius, where a high fold would otherwise close the lumen across the camera's path
        return self.radius * np.maximum(swell - folds, 0.1) + bumps.reshape(np.shape(z))


@dataclass
class TubeField:
    """`Tube` tabulated over [z0, z0 + dz·n) for fast ray casting; `implicit(points) > 0` inside, 0 on the wall.

    The centreline is interpolated linearly along z, the wall radius bicubically over (θ, z), so the
    wall is smooth and the same surface for every frame (the ground truth is exact for this surface).
    """

    z0: float
    dz: float
    centre: np.ndarray        # (n, 2) float32 centreline samples
    radius_map: np.ndarray    # (n_θ, n) float32 wall radius samples, θ = 2π·row/n_θ
    lipschitz: float = 4.0    # bounds |∇implicit| for what `make_tube` draws (steep fold flanks dominate)

    @classmethod
    def tabulate(cls, tube: Tube) -> "TubeField":
        """Sample `tube` on the grid of its bump map."""
        n_theta, n_z = tube.bump_map.shape
        z = tube.bump_z0 + tube.bump_dz * np.arange(n_z)
        theta = 2 * np.pi * np.arange(n_theta) / n_theta
        centre = np.stack(tube.centreline(z), axis=1).astype(np.float32)
        z_grid, theta_grid = np.broadcast_arrays(z[None, :], theta[:, None])
        radius_map = tube.wall_radius(z_grid.ravel(), theta_grid.ravel()).reshape(n_theta, n_z)
        return cls(tube.bump_z0, tube.bump_dz, centre, radius_map.astype(np.float32))

    def centreline(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c_x(z), c_y(z)) in metres, linear between samples."""
        column = np.clip((z - self.z0) / self.dz, 0, len(self.centre) - 1)
        c = _remap_points(self.centre[None], column, np.zeros_like(column))
        return c[:, 0], c[:, 1]

    def wall_radius(self, z: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Wall radius (N,) at (z, θ), bicubic between samples, periodic in θ."""
        column = (z - self.z0) / self.dz
        row = np.mod(theta, 2 * np.pi) * (self.radius_map.shape[0] / (2 * np.pi))
        return _remap_points(self.radius_map, column, row, cv2.INTER_CUBIC)

    def tube_coordinates(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (N, 3) → (z, θ, ρ): height, angle and distance from the centreline in its z-plane."""
        z = points[:, 2]
        cx, cy = self.centreline(z)
        dx, dy = points[:, 0] - cx, points[:, 1] - cy
        return z, np.arctan2(dy, dx), np.hypot(dx, dy)

    def implicit(self, points: np.ndarray) -> np.ndarray:
        """wall radius − ρ: (N,) metres, positive inside the tube."""
        z, theta, rho = self.tube_coordinates(points)
        return self.wall_radius(z, theta) - rho


def make_tube(rng: np.random.Generator, radius: float, z0: float, z1: float, dz: float = 1e-4,
              n_theta: int = 1024, bend: float = 1.0, fold_spacing: float = 1.0, fold_height: float = 1.0) -> Tube:
    """A random colon-like tube of mean `radius` metres; its bumps are defined for z in [z0, z1].

    `bend`, `fold_spacing` and `fold_height` scale the drawn bend amplitude, fold period and fold depth.
    """
    wavelengths = rng.uniform(0.08, 0.25, size=(2, 3))
    k = 2 * np.pi / wavelengths
    amplitude = bend * rng.uniform(0.4, 1.0, size=(2, 3)) * 0.1 / k  # slope ≤ ~0.3·bend per axis
    bend = np.stack([amplitude, k, rng.uniform(0, 2 * np.pi, size=(2, 3))], axis=-1)
    swell = np.stack([rng.uniform(0.05, 0.15, 2), 2 * np.pi / rng.uniform(0.05, 0.15, 2),
                      rng.uniform(0, 2 * np.pi, 2)], axis=-1)
    n_z = int(np.ceil((z1 - z0) / dz)) + 2
    mm = 1e-3 / dz
    bump_map = 0.04e-3 * radius / 0.018 * band_noise(rng, (n_theta, n_z), 2.5 * mm, 10 * mm, slope=2.0)
    return Tube(bend=bend, radius=radius, swell=swell, fold_period=fold_spacing * rng.uniform(1.2, 1.8) * radius,
                fold_width=rng.uniform(0.08, 0.12) * radius, fold_depth=fold_height * rng.uniform(0.3, 0.42),
                fold_phase=np.array([rng.uniform(0.05, 0.15), 2 * np.pi / rng.uniform(0.1, 0.2),
                                     rng.uniform(0, 2 * np.pi)]),
                bump_map=bump_map.astype(np.float32), bump_z0=float(z0), bump_dz=float(dz))


# ------------------------------------------------------------------------------------------- ray cast
def cast_rays(tube: TubeField, origin: np.ndarray, directions: np.ndarray, t_start: np.ndarray, t_far: float,
              max_steps: int = 400, bisections: int = 8) -> np.ndarray:
    """Ray parameter t of the first wall hit for rays `origin + t·directions` (N, 3); NaN when none by `t_far`.

    Rays start at `t_start` (N,), which must lie inside the tube. With directions whose camera-z
    component is 1, t is the z-depth. Sphere tracing steps by implicit/(L·|d|), at least 1.5 % of t so
    grazing rays still advance; the bracket around the first sign change is then bisected and closed by
    linear interpolation.
    """
    hit = np.full(len(directions), np.nan)
    norm = np.linalg.norm(directions, axis=1)
    active = np.arange(len(directions))
    t = np.asarray(t_start, dtype=directions.dtype).copy()
    f = tube.implicit(origin + t[:, None] * directions)
    empty = np.zeros(0, directions.dtype)
    brackets = [(np.zeros(0, np.int64), empty, empty, empty, empty)]
    for _ in range(max_steps):
        if active.size == 0:
            break
        step = np.maximum(f / (tube.lipschitz * norm[active]), 0.015 * t + 2e-5)
        t_next = t + step
        f_next = tube.implicit(origin + t_next[:, None] * directions[active])
        crossed = f_next <= 0
        brackets.append((active[crossed], t[crossed], f[crossed], t_next[crossed], f_next[crossed]))
        keep = ~crossed & (t_next < t_far)
        active, t, f = active[keep], t_next[keep], f_next[keep]
    rays, t_in, f_in, t_out, f_out = (np.concatenate(parts) for parts in zip(*brackets))
    if rays.size:
        hit[rays] = _refine(tube, origin, directions[rays], t_in, f_in, t_out, f_out, bisections)
    return hit


def cast_rays_coarse_to_fine(tube: TubeField, origin: np.ndarray, directions: np.ndarray, t_near: float,
                             t_far: float, stride: int = 4, margin: float = 0.85) -> np.ndarray:
    """`cast_rays` for an image of rays `directions (H, W, 3)` → t (H, W), NaN where nothing is hit.

    Every `stride`-th ray is cast first; each ray then starts at `margin` × the nearest hit among the 3×3
    coarse rays around it (from `t_near` again when that start is already outside the wall), which
    removes most of the empty-space steps.
    """
    height, width = directions.shape[:2]
    coarse = directions[::stride, ::stride]
    t_coarse = cast_rays(tube, origin, coarse.reshape(-1, 3), np.full(coarse.shape[0] * coarse.shape[1], t_near),
                         t_far).reshape(coarse.shape[:2])
    nearest = cv2.erode(np.nan_to_num(t_coarse, nan=t_far).astype(np.float32), np.ones((3, 3), np.uint8),
                        borderType=cv2.BORDER_REPLICATE)
    start = np.repeat(np.repeat(nearest, stride, 0), stride, 1)[:height, :width].ravel()
    rays = directions.reshape(-1, 3)
    start = np.maximum(margin * start, t_near).astype(rays.dtype)
    outside = tube.implicit(origin + start[:, None] * rays) <= 0
    start[outside] = t_near
    return cast_rays(tube, origin, rays, start, t_far).reshape(height, width)


def _refine(tube, origin, directions, t_in, f_in, t_out, f_out, bisections):
    """Shrink brackets [t_in (inside), t_out (outside)] by bisection, then interpolate the zero linearly."""
    for _ in range(bisections):
        t_mid = 0.5 * (t_in + t_out)
        f_mid = tube.implicit(origin + t_mid[:, None] * directions)
        inside = f_mid > 0
        t_in, f_in = np.where(inside, t_mid, t_in), np.where(inside, f_mid, f_in)
        t_out, f_out = np.where(inside, t_out, t_mid), np.where(inside, f_out, f_mid)
    return t_in + (t_out - t_in) * f_in / (f_in - f_out)


def surface_normals(tube: TubeField, points: np.ndarray, h: float = 2.5e-4) -> np.ndarray:
    """Unit wall normals (N, 3) pointing into the tube at wall `points` (where implicit = 0), by forward differences."""
    on_wall = tube.implicit(points)
    grad = np.empty_like(points)
    for axis in range(3):
        offset = np.zeros(3, points.dtype)
        offset[axis] = h
        grad[:, axis] = tube.implicit(points + offset) - on_wall
    return grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)


# -------------------------------------------------------------------------------------------- texture
@dataclass
class Mucosa:
    """Albedo mip levels (n_θ/2^l, n_z/2^l, 3) float32 in tube coordinates: column = (z − z0)/texel, row ∝ θ."""

    levels: list
    z0: float
    texel: float
    sheen: np.ndarray | None = None  # (n_θ/8, n_z/8) float32 ≥ 1: the specular's factor (wet patches, mucus)

    def specular_factor(self, z: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """(N,) the specular's factor at wall points: 1 on dry mucosa."""
        if self.sheen is None:
            return np.ones(len(z), np.float32)
        u = ((z - self.z0) / (8 * self.texel)).astype(np.float32)
        v = (np.mod(theta, 2 * np.pi) / (2 * np.pi) * self.sheen.shape[0]).astype(np.float32)
        return _remap_points(self.sheen, u, v)

    def sample(self, z: np.ndarray, theta: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) at wall points, blended across mip levels by the pixel footprint (metres)."""
        n_theta = self.levels[0].shape[0]
        lod = np.clip(np.log2(np.maximum(footprint / self.texel, 1.0)), 0, len(self.levels) - 1.001)
        base = np.floor(lod).astype(int)
        frac = (lod - base)[:, None].astype(np.float32)
        u = ((z - self.z0) / self.texel).astype(np.float32)
        v = (np.mod(theta, 2 * np.pi) / (2 * np.pi) * n_theta).astype(np.float32)
        albedo = np.zeros((len(z), 3), np.float32)
        for level in np.unique(np.concatenate([base, base + 1])):
            weight = np.where(base == level, 1 - frac[:, 0], 0) + np.where(base + 1 == level, frac[:, 0], 0)
            used = weight > 0
            if not used.any():
                continue
            scale = np.float32(2.0 ** -float(level))
            offset = np.float32(0.5 * scale - 0.5)  # texel centres of level l in level-0 units
            values = _remap_points(self.levels[level], u[used] * scale + offset, v[used] * scale + offset)
            albedo[used] += weight[used, None] * values
        return albedo


def _remap_points(table: np.ndarray, x: np.ndarray, y: np.ndarray, interpolation=cv2.INTER_LINEAR,
                  row: int = 4096) -> np.ndarray:
    """Look up `table (rows, cols[, C])` at (N,) column x / row y, wrapping around (OpenCV maps are limited
    to 32767 rows, so the N points are laid out in rows of `row`). Returns (N,) or (N, C)."""
    n = len(x)
    rows = -(-n // row)
    map_x, map_y = np.zeros(rows * row, np.float32), np.zeros(rows * row, np.float32)
    map_x[:n], map_y[:n] = x, y
    values = cv2.remap(table, map_x.reshape(rows, row), map_y.reshape(rows, row), interpolation,
                       borderMode=cv2.BORDER_WRAP)
    return values.reshape((rows * row,) + table.shape[2:])[:n]


def band_noise(rng: np.random.Generator, shape: tuple, wavelength_min: float, wavelength_max: float,
               slope: float = 1.0) -> np.ndarray:
    """Periodic noise (shape) with power ∝ 1/f^slope between the given wavelengths (texels), zero mean, unit std.

    Smooth bands are synthesised on a grid coarser by a power of two and upsampled (bicubic).
    """
    factor = 2 ** int(np.clip(np.log2(wavelength_min / 4), 0, 5))
    if factor > 1:
        coarse = band_noise(rng, (shape[0] // factor, shape[1] // factor), wavelength_min / factor,
                            wavelength_max / factor, slope)
        return cv2.resize(coarse.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    spectrum = np.fft.rfft2(rng.standard_normal(shape, dtype=np.float32))
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    f = np.hypot(fx, fy)
    band = (f >= 1.0 / wavelength_max) & (f <= 1.0 / wavelength_min)
    field = np.fft.irfft2(spectrum * band * np.where(f > 0, f, 1.0) ** (-slope / 2), s=shape)
    return (field - field.mean()) / max(field.std(), 1e-12)


def vessel_network(noise: np.ndarray, width: float) -> np.ndarray:
    """Lines of `width` texels (values in [0, 1]) along the zero crossings of band-limited noise.

    |noise| / |∇noise| is the distance to the nearest zero crossing, to first order.
    """
    gy, gx = np.gradient(noise)
    distance = np.abs(noise) / np.maximum(np.hypot(gx, gy), 1e-6)
    return np.exp(-0.5 * (distance / width) ** 2)


def make_mucosa(rng: np.random.Generator, z0: float, length: float, radius: float, texel: float = 1.2e-4,
                levels: int = 6, colour: tuple = (0.80, 0.42, 0.34), vessel_strength: float = 1.0,
                contrast: float = 1.0, wetness: float = 0.0, mucus: float = 0.0) -> Mucosa:
    """A mucosa albedo in tube coordinates: a base `colour` with several scales of noise (× `contrast`),
    vessels (opacity × `vessel_strength`) and blotches; with `wetness` or `mucus`, a sheen map of wet patches
    and pale glossy strands (drawn after the albedo, so a dry scene's albedo is the same for its seed)."""
    n_z = int(np.ceil(length / texel / 64) * 64)
    n_theta = int(np.ceil(2 * np.pi * radius / texel / 64) * 64)
    shape = (n_theta, n_z)
    mm = 1e-3 / texel  # texels per millimetre
    base = np.array(colour, np.float32)
    texture = np.broadcast_to(base, shape + (3,)).copy()
    texture *= (1 + 0.12 * contrast * band_noise(rng, shape, 1 * mm, 40 * mm, slope=2.0))[..., None].astype(np.float32)
    texture += (0.05 * contrast * band_noise(rng, shape, 2 * mm, 20 * mm))[..., None].astype(np.float32) * [0, 0.6, 0.4]
    texture *= (1 + 0.04 * contrast * band_noise(rng, shape, 0.25 * mm, 1.0 * mm))[..., None].astype(np.float32)
    blotch = np.clip(band_noise(rng, shape, 2 * mm, 10 * mm) - 1.3, 0, None)[..., None].astype(np.float32)
    texture += blotch * np.array([0.12, 0.12, 0.03], np.float32)
    vessel_colour = np.array([0.50, 0.10, 0.14], np.float32)
    for wavelengths, width, strength in (((5 * mm, 15 * mm), 2.5, 0.7), ((1.5 * mm, 5 * mm), 1.5, 0.5),
                                         ((0.6 * mm, 2 * mm), 1.0, 0.35)):
        lines = vessel_network(band_noise(rng, shape, *wavelengths), width)
        # keep only some stretches of each contour so that vessels branch and end instead of closing into cells
        patchy = np.clip(band_noise(rng, shape, 3 * mm, 12 * mm) - 0.2, 0, 1)
        alpha = np.clip(vessel_strength * strength * lines * patchy, 0, 1)[..., None].astype(np.float32)
        texture = texture * (1 - alpha) + vessel_colour * alpha
    sheen = None
    if wetness > 0 or mucus > 0:
        coarse = (shape[0] // 8, shape[1] // 8)
        wet = np.clip(band_noise(rng, coarse, 0.5 * mm, 4 * mm), 0, None)
        strands = vessel_network(band_noise(rng, shape, 2 * mm, 8 * mm), 3.0) \
            * np.clip(band_noise(rng, shape, 4 * mm, 16 * mm) - 0.8, 0, 1)
        alpha = np.clip(mucus * strands, 0, 1)[..., None].astype(np.float32)
        texture = texture * (1 - alpha) + np.array([0.90, 0.86, 0.72], np.float32) * alpha
        strands_coarse = cv2.resize(strands.astype(np.float32), coarse[::-1], interpolation=cv2.INTER_AREA)
        sheen = (1 + 3 * wetness * np.clip(wet - 0.3, 0, 1) + 4 * mucus * strands_coarse).astype(np.float32)
    texture = np.clip(texture, 0.02, 1.0).astype(np.float32)
    mips = [texture]
    for _ in range(levels - 1):
        mips.append(cv2.resize(mips[-1], (mips[-1].shape[1] // 2, mips[-1].shape[0] // 2),
                               interpolation=cv2.INTER_AREA))
    return Mucosa(levels=mips, z0=z0, texel=texel, sheen=sheen)


# ----------------------------------------------------------------------------------------- trajectory
def look_rotation(forward: np.ndarray) -> np.ndarray:
    """world_R_cam (3, 3) for an optical frame looking along `forward` (z) with its y axis towards world +y."""
    z = forward / np.linalg.norm(forward)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def smooth_wander(rng: np.random.Generator, time: np.ndarray, amplitude: float, period_range: tuple) -> np.ndarray:
    """A smooth random signal over `time` (s): two sinusoids with periods drawn from `period_range`."""
    period = rng.uniform(*period_range, size=2)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    return amplitude * (0.6 * np.sin(2 * np.pi * time / period[0] + phase[0])
                        + 0.4 * np.sin(2 * np.pi * time / period[1] + phase[1]))


def camera_trajectory(rng: np.random.Generator, tube: Tube, frames: int, fps: float, speed: float
                      ) -> np.ndarray:
    """world_T_cam (frames, 4, 4): forward along the tube at a varying speed, off-centre, with wobble and roll.

    The camera advances at most 1.6·speed and starts at z = 2 cm.
    """
    time = np.arange(frames) / fps
    z = 0.02 + np.cumsum(speed / fps * (1 + smooth_wander(rng, time, 0.6, (2, 5))))
    cx, cy = tube.centreline(z)
    position = np.stack([cx + smooth_wander(rng, time, 0.3 * tube.radius, (2, 6)),
                         cy + smooth_wander(rng, time, 0.3 * tube.radius, (2, 6)), z], 1)
    ahead_x, ahead_y = tube.centreline(z + 2 * tube.radius)
    forward = np.stack([ahead_x, ahead_y, z + 2 * tube.radius], 1) - position
    yaw, pitch, roll = (smooth_wander(rng, time, 0.18, (1.5, 4)), smooth_wander(rng, time, 0.15, (1.5, 4)),
                        smooth_wander(rng, time, 0.5, (4, 10)))
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        poses[i, :3, :3] = look_rotation(forward[i]) @ _euler(yaw[i], pitch[i], roll[i])
        poses[i, :3, 3] = position[i]
    return poses


def exposure_gains(rng: np.random.Generator, frames: int, fps: float, variation: float) -> np.ndarray:
    """(frames,) light × gain factors: the endoscope's auto-exposure hunting, exp(±variation) over ~1–3 s."""
    return np.exp(smooth_wander(rng, np.arange(frames) / fps, variation, (1.0, 3.0)))


def _euler(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = R_y(yaw) R_x(pitch) R_z(roll) in the optical frame (y down, z forward)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    R_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    R_x = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    R_z = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return R_y @ R_x @ R_z


# -------------------------------------------------------------------------------------------- shading
def shade(albedo: np.ndarray, normals: np.ndarray, to_camera: np.ndarray, distance: np.ndarray,
          light_power: float, specular=0.25, shininess: float = 40.0, falloff: float = 2.0) -> np.ndarray:
    """Linear radiance (N, 3) under a point light at the camera; `specular` a number or (N,) per point.

    Lambert (albedo·cos) plus Blinn–Phong (with the light at the eye the half vector is the view vector),
    both × light_power / distance^falloff (2: inverse square, at the sample scene's 1.8 cm radius).
    """
    cos = np.clip(np.sum(normals * to_camera, axis=1), 0.0, 1.0)
    # other exponents than 2 keep the radiance at 1.8 cm where the inverse square puts it
    irradiance = (light_power / distance ** 2 * (0.018 / distance) ** (falloff - 2.0))[:, None]
    return irradiance * (albedo * cos[:, None] + np.reshape(specular, (-1, 1)) * cos[:, None] ** shininess)


def vignetting(height: int, width: int, strength: float = 0.45) -> np.ndarray:
    """(H, W) lens fall-off: 1 at the centre, 1 − strength at the corners (quadratic in radius)."""
    v, u = np.mgrid[0:height, 0:width]
    r2 = ((u - (width - 1) / 2) / (width / 2)) ** 2 + ((v - (height - 1) / 2) / (height / 2)) ** 2
    return (1.0 - strength * r2 / 2.0).astype(np.float32)


def sensor_response(radiance: np.ndarray, rng: np.random.Generator, noise_std: float, gamma: float = 2.2
                    ) -> np.ndarray:
    """Linear radiance (H, W, 3) → uint8 sRGB-like image: shot and read noise, clipping, response 1/`gamma`."""
    signal = np.clip(radiance, 0.0, None)
    noisy = signal + rng.standard_normal(signal.shape) * noise_std * (0.5 + np.sqrt(signal))
    return np.round(255.0 * np.clip(noisy, 0.0, 1.0) ** (1 / gamma)).astype(np.uint8)


def motion_blur(radiance: np.ndarray, length: float, angle: float) -> np.ndarray:
    """Linear radiance (H, W, 3) averaged along a line of `length` px at `angle` radians (no blur below 1 px)."""
    if length < 1.0:
        return radiance
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    centre, half = size // 2, length / 2
    for t in np.linspace(-half, half, 4 * size):
        kernel[int(round(centre + t * np.sin(angle))), int(round(centre + t * np.cos(angle)))] = 1.0
    return cv2.filter2D(radiance, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def jpeg_roundtrip(image: np.ndarray, quality: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB through JPEG at `quality` and back: a recording's compression."""
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ------------------------------------------------------------------------------- brightness (MonoPCC)
def perturb_global(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """HSV V channel × k, k drawn uniformly from [0.8, 0.9] ∪ [1.1, 1.2]."""
    k = rng.uniform(0.8, 0.9) if rng.random() < 0.5 else rng.uniform(1.1, 1.2)
    return _scale_value(image, np.float32(k))


def perturb_local(image: np.ndarray, rng: np.random.Generator, spots: tuple = (1, 3)) -> np.ndarray:
    """V channel × (1 + Σ Gaussian spots): 1–3 randomly placed bright or dark spots of ±30–60 %."""
    height, width = image.shape[:2]
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    gain = np.ones((height, width), np.float32)
    for _ in range(rng.integers(spots[0], spots[1] + 1)):
        centre_u, centre_v = rng.uniform(0, width), rng.uniform(0, height)
        sigma = rng.uniform(0.06, 0.18) * np.hypot(width, height)
        amplitude = rng.uniform(0.3, 0.6) * rng.choice([-1.0, 1.0])
        gain += amplitude * np.exp(-((u - centre_u) ** 2 + (v - centre_v) ** 2) / (2 * sigma ** 2))
    return _scale_value(image, np.clip(gain, 0.1, None)[..., None])


def _scale_value(image: np.ndarray, gain) -> np.ndarray:
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 2:3] = np.clip(hsv[..., 2:3] * gain, 0, 255)
    return cv2.cvtColor(np.round(hsv).astype(np.uint8), cv2.COLOR_HSV2RGB)


def perturb_brightness(image: np.ndarray, mode: str, rng: np.random.Generator) -> np.ndarray:
    """Apply the MonoPCC perturbation `mode` ("none", "global", "global+local") to an RGB uint8 image."""
    if mode not in PERTURBATIONS:
        raise ValueError(f"perturbation must be one of {PERTURBATIONS}, got {mode!r}")
    if mode == "none":
        return image
    image = perturb_global(image, rng)
    return perturb_local(image, rng) if mode == "global+local" else image


# -------------------------------------------------------------------------------------------- render
@dataclass
class Scene:
    """Everything a sequence needs: the tube, its mucosa, the camera path and exposure, per-pixel camera rays."""

    config: SyntheticConfig
    tube: TubeField
    mucosa: Mucosa
    world_T_cam: np.ndarray                       # (frames, 4, 4)
    gains: np.ndarray                             # (frames,) exposure
    rays: np.ndarray = field(repr=False)          # (H·W, 3) K⁻¹·(u, v, 1): camera rays with unit z
    vignette: np.ndarray = field(repr=False)      # (H, W)
    field_of_view: np.ndarray = field(repr=False)  # (H, W) bool, True where the optics see the scene


def make_scene(config: SyntheticConfig) -> Scene:
    """Draw the tube, texture and trajectory for `config.seed`.

    The camera path and exposure of a shorter sequence are a prefix of a longer one's; the tube and its
    texture are the same while the tube length (travel + 2·max_depth, rounded up to SCENE_QUANTUM) is.
    """
    def stream(part: int) -> np.random.Generator:
        return np.random.default_rng([config.seed, 0, part])

    z_start = -0.02
    travel = 1.6 * config.speed * config.frames / config.fps  # the most the camera can advance
    z_end = z_start + SCENE_QUANTUM * np.ceil((0.04 + travel + 2.0 * config.max_depth) / SCENE_QUANTUM)
    tube = make_tube(stream(0), config.radius, z_start, z_end, bend=config.bend,
                     fold_spacing=config.fold_spacing, fold_height=config.fold_height)
    world_T_cam = camera_trajectory(stream(1), tube, config.frames, config.fps, config.speed)
    gains = exposure_gains(stream(2), config.frames, config.fps, config.exposure_variation)
    mucosa = make_mucosa(stream(3), z_start, z_end - z_start, config.radius, colour=config.texture_colour,
                         vessel_strength=config.vessel_strength, contrast=config.texture_contrast,
                         wetness=config.wetness, mucus=config.mucus)
    field = TubeField.tabulate(tube)
    v, u = np.mgrid[0:config.height, 0:config.width]
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    rays = pixels @ np.linalg.inv(config.K).T
    return Scene(config, field, mucosa, world_T_cam, gains, rays,
                 vignetting(config.height, config.width, config.vignetting),
                 shape_mask(config.fov_shape, config.height, config.width, config.fov_extent))


def render_frame(scene: Scene, index: int) -> Frame:
    """Frame `index` of the scene: image, exact z-depth (NaN beyond max_depth or no hit) and pose."""
    config = scene.config
    rng = np.random.default_rng([config.seed, 1, index])
    world_T_cam = scene.world_T_cam[index]
    origin = world_T_cam[:3, 3].astype(np.float32)
    directions = (scene.rays @ world_T_cam[:3, :3].T).astype(np.float32)
    t_far = 1.25 * config.max_depth
    t = cast_rays_coarse_to_fine(scene.tube, origin, directions.reshape(config.height, config.width, 3),
                                 t_near=1e-3, t_far=t_far).ravel()
    hit = np.flatnonzero(np.isfinite(t))
    points = origin + t[hit, None] * directions[hit]
    distance = t[hit] * np.linalg.norm(directions[hit], axis=1)
    to_camera = -directions[hit] / np.linalg.norm(directions[hit], axis=1, keepdims=True)
    normals = surface_normals(scene.tube, points)
    z, theta, _ = scene.tube.tube_coordinates(points)
    cos = np.clip(np.sum(normals * to_camera, axis=1), 0.25, 1.0)
    albedo = scene.mucosa.sample(z, theta, footprint=distance / config.K[0, 0] / cos)
    radiance = np.zeros((config.height * config.width, 3), np.float32)
    # the lumen fades to black before t_far, so the end of the ray cast leaves no edge in the image
    fade = np.clip((t_far - t[hit]) / (0.3 * config.max_depth), 0.0, 1.0)[:, None]
    light_power = config.light_power * config.radius ** 2 * scene.gains[index]
    specular = config.specular * scene.mucosa.specular_factor(z, theta)
    radiance[hit] = fade * shade(albedo, normals, to_camera, distance, light_power, specular, config.shininess,
                                 config.falloff)
    radiance = radiance.reshape(config.height, config.width, 3) * scene.vignette[..., None]
    radiance *= np.asarray(config.white_balance, np.float32)
    if config.motion_blur > 0:
        blur = np.random.default_rng([config.seed, 2, index]).uniform(size=2)
        radiance = motion_blur(radiance, config.motion_blur * blur[0], np.pi * blur[1])
    image = sensor_response(radiance, rng, config.noise_std, config.response_gamma)
    if config.jpeg_quality:
        image = jpeg_roundtrip(image, config.jpeg_quality)
    image = perturb_brightness(image, config.perturbation, rng)
    depth = t.reshape(config.height, config.width).astype(np.float32)
    depth[~(depth <= config.max_depth)] = np.nan
    image[~scene.field_of_view] = 0  # the black frame around the optics' field of view: no scene, no depth
    depth[~scene.field_of_view] = np.nan
    odom_T_cam = np.linalg.inv(scene.world_T_cam[0]) @ world_T_cam
    stamp_ns = config.start_stamp_ns + int(round(index * 1e9 / config.fps))
    return Frame(image, depth, odom_T_cam, config.K, stamp_ns)


def render_sequence(config: SyntheticConfig, workers: int = 1) -> Iterator[Frame]:
    """Frames 0 … config.frames − 1 in order, deterministic for `config.seed` whatever `workers` is.

    `workers > 1` renders frames in worker processes, started fresh ("spawn": safe in a process that already
    runs threads, as torch, OpenMP and DDS do) and each handed the scene once.
    """
    scene = make_scene(config)
    if workers <= 1:
        yield from (render_frame(scene, index) for index in range(config.frames))
        return
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers, initializer=_adopt_scene, initargs=(scene,)) as pool:
        yield from pool.imap(_render_adopted, range(config.frames), chunksize=2)


_worker_scene: Scene | None = None


def _adopt_scene(scene: Scene) -> None:
    global _worker_scene
    _worker_scene = scene


def _render_adopted(index: int) -> Frame:
    return render_frame(_worker_scene, index)


def write_synthetic_bag(path: str | Path, config: SyntheticConfig, storage: str = "mcap",
                        compressed: bool = False, jpeg_quality: int = 92, workers: int = 1,
                        progress: Callable[[int], None] | None = None) -> Path:
    """Render `config` into a bag in the recording layout of `monopcc.data.bag`; returns the bag directory.

    `compressed=True` stores jpeg CompressedImages, the depth as compressedDepth png (inverse depth,
    ≈ 1e-4 relative error) and zstd-compresses the storage. `progress(frames_done)` is called after each frame.
    """
    from .bag import RecordingWriter

    with RecordingWriter(path, storage, compressed_images=compressed, compressed_depth=compressed, compress=compressed,
                         jpeg_quality=jpeg_quality, depth_max=2 * config.max_depth) as writer:
        for index, frame in enumerate(render_sequence(config, workers)):
            writer.write_frame(frame.stamp_ns, frame.image, frame.K, frame.depth, frame.odom_T_cam)
            if progress is not None:
                progress(index + 1)
    return Path(path)


# ------------------------------------------------------------------------------ varied training scenes
# per setting: the range `random_config` draws from (uniform; log-uniform for the multiplicative ones)
SCENE_RANGES = {
    "radius": (0.012, 0.026), "bend": (0.3, 2.0), "fold_spacing": (0.7, 1.6), "fold_height": (0.4, 1.4),
    "vessel_strength": (0.2, 1.5), "texture_contrast": (0.5, 2.0), "light_power": (0.8, 3.2),
    "falloff": (1.6, 2.4), "specular": (0.0, 0.6), "shininess": (10.0, 80.0), "vignetting": (0.1, 0.6),
    "noise_std": (0.002, 0.02), "exposure_variation": (0.1, 0.6), "speed": (0.008, 0.035),
}
TEXTURE_FAMILIES = {  # mucosa base albedos: pink colon, pale, red inflamed, yellowish, dark
    "pink": (0.80, 0.42, 0.34), "pale": (0.85, 0.62, 0.55), "red": (0.75, 0.25, 0.22),
    "yellow": (0.82, 0.58, 0.36), "dark": (0.55, 0.28, 0.25)}
IMAGE_SIZES = ((320, 256), (256, 208), (288, 224), (240, 192))  # (width, height)
FOCAL_RANGE = (0.6, 1.05)  # fx / W; fy follows from square pixels and the image's aspect


# What each stands for in real video: wet mucosa and mucus give clustered specular highlights that move with the
# tissue; the response curve, the white balance, JPEG and motion blur are the camera and the recording's; the
# field of view is the scope's optics in a black frame (`monopcc.data.fov.SHAPES`, its extent the second range).
APPEARANCE_RANGES = {
    "wetness": (0.0, 1.5), "mucus": (0.0, 0.6), "response_gamma": (1.6, 2.8), "white_balance": (0.8, 1.2),
    "motion_blur": (0.0, 4.0), "jpeg_quality": (35, 95), "fov": (("full", "circle", "octagon", "rounded"), (0.8, 1.1)),
}


@dataclass(frozen=True)
class SceneFamily:
    """What `random_config` draws a scene from: per-setting ranges (`SCENE_RANGES` layout), texture base
    colours, image sizes (width, height), the range of fx / W and the camera's and wet tissue's ranges
    (`APPEARANCE_RANGES` layout; empty: the renderer's defaults, dry tissue through an ideal camera)."""

    ranges: dict
    textures: dict
    image_sizes: tuple
    focal_range: tuple
    appearance: dict = field(default_factory=dict)


# A second family stands in for another endoscope and organ: narrower lumens, light that falls off faster,
# a wider field of view on square sensors, more noise and other tissue colours. No bundled model trained on it.
SCENE_FAMILIES = {
    "colon": SceneFamily(SCENE_RANGES, TEXTURE_FAMILIES, IMAGE_SIZES, FOCAL_RANGE),
    "narrow": SceneFamily(
        {**SCENE_RANGES, "radius": (0.008, 0.013), "falloff": (2.4, 3.0), "noise_std": (0.015, 0.035),
         "light_power": (0.8, 2.4), "speed": (0.006, 0.02), "vignetting": (0.4, 0.8), "fold_height": (0.3, 0.8)},
        {"ivory": (0.88, 0.74, 0.62), "purple": (0.62, 0.36, 0.45), "orange": (0.86, 0.48, 0.26)},
        ((256, 256), (224, 224)), (0.42, 0.58)),
    # Cavities whose walls fill the view (sinus, bladder-like): a narrow, sharply bending lumen with bulging folds
    # close to the scope, slow hand-held motion, wet tissue, a camera and a field of view drawn per scene.
    "sinus": SceneFamily(
        {**SCENE_RANGES, "radius": (0.005, 0.011), "bend": (1.5, 3.5), "fold_spacing": (0.4, 1.0),
         "fold_height": (0.8, 1.5), "speed": (0.004, 0.014), "specular": (0.2, 0.8), "shininess": (20.0, 120.0),
         "light_power": (1.5, 4.0), "texture_contrast": (0.3, 1.0), "vessel_strength": (0.2, 1.0)},
        {**TEXTURE_FAMILIES, "ivory": (0.88, 0.74, 0.62)}, ((320, 256), (320, 240), (256, 256)), (0.45, 0.8),
        APPEARANCE_RANGES),
    # A wide cavity with dense high folds (stomach-like rugae), the same camera and tissue draws.
    "stomach": SceneFamily(
        {**SCENE_RANGES, "radius": (0.026, 0.04), "fold_spacing": (0.35, 0.7), "fold_height": (1.0, 1.6),
         "speed": (0.008, 0.025), "specular": (0.2, 0.8), "light_power": (1.6, 4.0)},
        TEXTURE_FAMILIES, IMAGE_SIZES, (0.5, 0.9), APPEARANCE_RANGES),
}


def random_config(seed: int, frames: int = 150, perturbation: str = "none", fps: float = 30.0,
                  max_depth: float = 0.15, family: str = "colon") -> SyntheticConfig:
    """A scene whose shape, texture, lighting, noise, motion, field of view and image size are drawn
    for `seed` from the `SCENE_FAMILIES` entry `family` (the "colon" family: `SCENE_RANGES`,
    `TEXTURE_FAMILIES`, `IMAGE_SIZES` and `FOCAL_RANGE`)."""
    if family not in SCENE_FAMILIES:
        raise ValueError(f"scene family must be one of {sorted(SCENE_FAMILIES)}, got {family!r}")
    scenes = SCENE_FAMILIES[family]
    rng = np.random.default_rng([seed, 7] if family == "colon" else [seed, 7, list(SCENE_FAMILIES).index(family)])
    values = {}
    for name, (low, high) in scenes.ranges.items():
        multiplicative = name in ("bend", "fold_spacing", "fold_height", "vessel_strength", "texture_contrast",
                                  "light_power", "noise_std")
        values[name] = float(np.exp(rng.uniform(np.log(low), np.log(high))) if multiplicative
                             else rng.uniform(low, high))
    texture = list(scenes.textures)[rng.integers(len(scenes.textures))]
    tint = rng.uniform(0.92, 1.08, size=3)
    colour = tuple(float(c) for c in np.clip(np.array(scenes.textures[texture]) * tint, 0.05, 0.95))
    width, height = scenes.image_sizes[rng.integers(len(scenes.image_sizes))]
    fx = rng.uniform(*scenes.focal_range)
    fy = fx * width / height
    K = ((fx, 0.0, rng.uniform(0.47, 0.53)), (0.0, fy, rng.uniform(0.47, 0.53)), (0.0, 0.0, 1.0))
    return SyntheticConfig(width=width, height=height, frames=frames, fps=fps, seed=seed, K_normalised=K,
                           perturbation=perturbation, max_depth=max_depth, texture_colour=colour, **values,
                           **random_appearance(rng, scenes.appearance))


def drawn_response_gamma(seed: int, low: float, high: float) -> float:
    """A camera response exponent (`SyntheticConfig.response_gamma`) drawn log-uniformly from [low, high] for scene
    `seed`, from a stream of its own: the scene's other draws do not change."""
    return float(np.exp(np.random.default_rng([seed, 11]).uniform(np.log(low), np.log(high))))


def random_appearance(rng: np.random.Generator, ranges: dict) -> dict:
    """The `SyntheticConfig` settings of the camera and the wet tissue drawn uniformly from `ranges`
    (`APPEARANCE_RANGES` layout: the white balance's two ranges are the red and blue gains against green; JPEG in
    one scene of four is off; the field of view's shape uniform, its extent uniform); {} for no ranges."""
    if not ranges:
        return {}
    draw = {name: float(rng.uniform(*ranges[name])) for name in ("wetness", "mucus", "response_gamma", "motion_blur")}
    red, blue = rng.uniform(*ranges["white_balance"], size=2)
    quality = int(rng.integers(ranges["jpeg_quality"][0], ranges["jpeg_quality"][1] + 1))
    shapes, extent = ranges["fov"]
    return {**draw, "white_balance": (float(red), 1.0, float(blue)),
            "jpeg_quality": quality if rng.random() < 0.75 else 0,
            "fov_shape": str(shapes[rng.integers(len(shapes))]), "fov_extent": float(rng.uniform(*extent))}
