"""Camera geometry of view synthesis (paper Eq. 1–2): p_s = K·T_t→s·D_t·K⁻¹·p_t, then bilinear sampling.

Conventions (docs/ARCHITECTURE.md): camera optical frame, 4×4 homogeneous K and poses, and a
`T_target_to_source` maps points of the target camera's frame into the source camera's frame.
"""
import torch
import torch.nn.functional as F

_EPS = 1e-7
# SCARED's intrinsics normalised by image size (fx/W, fy/H, cx/W, cy/H), as the official loader stores them:
# the default of the renderer, the released weights and the tests
SCARED_K_NORMALISED = ((0.82, 0.0, 0.5), (0.0, 1.02, 0.5), (0.0, 0.0, 1.0))


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Homogeneous pixel coordinates (3, H·W), row-major: (x, y, 1) with x the column index."""
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(height * width, dtype=dtype, device=device)])


def backproject(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to a camera point: D·K⁻¹·p.

    depth (B,1,H,W), inv_K (B,4,4) -> homogeneous points (B,4,H·W) in the depth's camera frame.
    """
    batch, _, height, width = depth.shape
    rays = inv_K[:, :3, :3] @ pixel_grid(height, width, depth.dtype, depth.device)
    points = depth.reshape(batch, 1, -1) * rays
    return torch.cat([points, torch.ones_like(points[:, :1])], dim=1)


def project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Move points with T, project with K and normalise to grid_sample coordinates.

    points (B,4,N) with N = H·W, K and T (B,4,4) -> grid (B,H,W,2) in [−1, 1] where −1/+1 are the
    centres of the first/last pixel (x/(W−1), y/(H−1)), so it pairs with `align_corners=True`.
    """
    camera = ((K @ T)[:, :3, :]) @ points
    pixels = camera[:, :2] / (camera[:, 2:3] + _EPS)
    pixels = pixels.reshape(points.shape[0], 2, height, width).permute(0, 2, 3, 1)
    scale = pixels.new_tensor([width - 1, height - 1])
    return (pixels / scale - 0.5) * 2


def sample(image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear sampling with border padding: image (B,C,H,W) at grid (B,H',W',2) -> (B,C,H',W')."""
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


def reproject(image_from: torch.Tensor, depth_to: torch.Tensor, T_to_to_from: torch.Tensor,
              K: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """The image `image_from` (B,C,H,W) as seen from the view whose depth `depth_to` (B,1,H,W) is given.

    T_to_to_from (B,4,4) maps points of that view into the frame of `image_from`.
    """
    height, width = depth_to.shape[-2:]
    return sample(image_from, project(backproject(depth_to, inv_K), K, T_to_to_from, height, width))


def valid_projection(grid: torch.Tensor) -> torch.Tensor:
    """Where a sampling grid (B,H,W,2) lands inside the image: (B,1,H,W) bool.

    The edge pixels of an identity warp land on ±1 up to rounding, hence the 1e-5 slack (≪ 1 pixel).
    """
    return (grid.abs() <= 1 + 1e-5).all(dim=-1).unsqueeze(1)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms T (B,4,4): [Rᵀ | −Rᵀt]."""
    rotation_t = T[:, :3, :3].transpose(1, 2)
    out = T.clone()
    out[:, :3, :3] = rotation_t
    out[:, :3, 3] = -(rotation_t @ T[:, :3, 3:]).squeeze(-1)
    return out


def rot_from_axisangle(axisangle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula R = I + sinθ·[k]× + (1 − cosθ)·[k]×², k = v/θ.

    axisangle (B,1,3) -> homogeneous rotation (B,4,4). A zero vector gives the identity.
    """
    vec = axisangle.reshape(-1, 3)
    angle = vec.norm(dim=1, keepdim=True)
    kx, ky, kz = (vec / (angle + _EPS)).unbind(dim=1)
    zero = torch.zeros_like(kx)
    skew = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], dim=1).reshape(-1, 3, 3)
    angle = angle.unsqueeze(-1)
    eye = torch.eye(3, dtype=vec.dtype, device=vec.device)
    rotation = eye + torch.sin(angle) * skew + (1 - torch.cos(angle)) * (skew @ skew)
    out = torch.eye(4, dtype=vec.dtype, device=vec.device).repeat(vec.shape[0], 1, 1)
    out[:, :3, :3] = rotation
    return out


def transformation_from_parameters(axisangle: torch.Tensor, translation: torch.Tensor,
                                   invert: bool = False) -> torch.Tensor:
    """4×4 pose from network outputs: [R | t] = T(t)·R, or its inverse Rᵀ·T(−t) when `invert`.

    axisangle, translation (B,1,3) -> (B,4,4).
    """
    pose = rot_from_axisangle(axisangle)
    pose[:, :3, 3] = translation.reshape(-1, 3)
    return invert_pose(pose) if invert else pose


def scale_intrinsics(K_normalised: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel intrinsics at (height, width) from K stored normalised by image size.

    K_normalised (3,3) or (B,3,3) with rows (fx/W, 0, cx/W), (0, fy/H, cy/H), (0, 0, 1) -> K (B,4,4).
    """
    K_normalised = torch.as_tensor(K_normalised, dtype=torch.float32)
    if K_normalised.shape[-2:] != (3, 3):
        raise ValueError(f"K_normalised must be (3,3) or (B,3,3), got {tuple(K_normalised.shape)}")
    K3 = K_normalised.reshape(-1, 3, 3)
    K = torch.eye(4, dtype=K3.dtype, device=K3.device).repeat(K3.shape[0], 1, 1)
    K[:, :3, :3] = K3
    K[:, 0, :3] *= width
    K[:, 1, :3] *= height
    return K


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float):
    """Map the sigmoid output to depth in [min_depth, max_depth] linearly in inverse depth.

    disp (any shape) in [0, 1] -> (scaled_disp, depth), same shape.
    """
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


RANGE_MARGIN = 0.01  # a depth within 1 % of a limit of `disp_to_depth` counts as clipped there


def saturated_shares(depth, min_depth: float, max_depth: float, margin: float = RANGE_MARGIN) -> tuple[float, float]:
    """The shares of `depth` (a non-empty numpy array, any shape, in the limits' units) at the near and the far
    end of a model's range [min_depth, max_depth]: depths it cannot express, clipped there."""
    return float((depth <= min_depth * (1 + margin)).mean()), float((depth >= max_depth * (1 - margin)).mean())


def triangulation_scale(depth: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(B,) the median over a pair's triangulated inliers of D_t(x, y) / z: the length, in D_t's units, of the
    unit translation the points were triangulated with; NaN where a pair has none.

    depth: D_t (B,1,H,W); points (B,N,3) rows (x, y in [0, 1] of the image, z), NaN rows pad."""
    grid = (points[:, :, None, :2] * 2 - 1).nan_to_num(0.0)  # (B,N,1,2), align_corners: 0 and 1 are pixel centres
    sampled = F.grid_sample(depth, grid, mode="bilinear", align_corners=True)[:, 0, :, 0]  # (B,N)
    return torch.nanmedian(sampled / points[..., 2], dim=1).values
