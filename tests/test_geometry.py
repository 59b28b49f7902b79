"""Geometry against the official layers.py reference cases, plus the identities the warp relies on."""
import math

import numpy as np
import pytest
import torch

from monopcc import geometry


def _load(reference_dir, name):
    return {k: torch.from_numpy(v) for k, v in np.load(reference_dir / name).items()}


@pytest.mark.parametrize("name", ["ref_warp_256x320.npz", "ref_warp_32x40_scale3.npz"])
def test_warp_coordinates_match_reference(reference_dir, name):
    ref = _load(reference_dir, name)
    height, width = ref["depth"].shape[-2:]
    points = geometry.backproject(ref["depth"], ref["inv_K"])
    if "cam_points" in ref:
        torch.testing.assert_close(points, ref["cam_points"], atol=1e-5, rtol=1e-5)
    grid = geometry.project(points, ref["K"], ref["T"], height, width)
    assert grid.shape == (1, height, width, 2)
    torch.testing.assert_close(grid, ref["pix_coords"], atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("scale", [0, 3])
def test_scale_intrinsics_matches_reference_loader(reference_dir, scale):
    ref = _load(reference_dir, "ref_warp_256x320.npz" if scale == 0 else "ref_warp_32x40_scale3.npz")
    K_normalised = torch.tensor(geometry.SCARED_K_NORMALISED)
    K = geometry.scale_intrinsics(K_normalised, 256 // 2 ** scale, 320 // 2 ** scale)
    torch.testing.assert_close(K, ref["K"])
    torch.testing.assert_close(torch.linalg.inv(K), ref["inv_K"], atol=1e-6, rtol=1e-5)


def test_scale_intrinsics_rejects_bad_shape():
    with pytest.raises(ValueError, match="K_normalised"):
        geometry.scale_intrinsics(torch.eye(4), 10, 10)


def test_transformation_from_parameters_matches_reference(reference_dir):
    ref = _load(reference_dir, "ref_transformation_from_parameters.npz")
    assert ref["axisangle"].norm(dim=-1).max() > 1.0, "reference should include large angles"
    torch.testing.assert_close(geometry.rot_from_axisangle(ref["axisangle"]), ref["rot_from_axisangle"],
                               atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(geometry.transformation_from_parameters(ref["axisangle"], ref["translation"]),
                               ref["M"], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(
        geometry.transformation_from_parameters(ref["axisangle"], ref["translation"], invert=True),
        ref["M_invert"], atol=1e-6, rtol=1e-6)


def test_rotation_is_orthonormal_and_inverse_composes_to_identity():
    g = torch.Generator().manual_seed(0)
    axisangle = torch.randn(6, 1, 3, generator=g) * 2.0
    translation = torch.randn(6, 1, 3, generator=g)
    T = geometry.transformation_from_parameters(axisangle, translation)
    R = T[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(6, 3, 3), atol=1e-5, rtol=0)
    T_inv = geometry.transformation_from_parameters(axisangle, translation, invert=True)
    torch.testing.assert_close(T @ T_inv, torch.eye(4).expand(6, 4, 4), atol=1e-5, rtol=0)
    torch.testing.assert_close(geometry.invert_pose(T), T_inv, atol=1e-6, rtol=0)
    # Rotation about z by 90°: x axis goes to y.
    Rz = geometry.rot_from_axisangle(torch.tensor([[[0.0, 0.0, math.pi / 2]]]))
    torch.testing.assert_close(Rz[0, :3, 0], torch.tensor([0.0, 1.0, 0.0]), atol=1e-6, rtol=0)


def test_disp_to_depth_matches_reference(reference_dir):
    ref = _load(reference_dir, "ref_disp_to_depth.npz")
    for max_depth in (100, 150):
        scaled, depth = geometry.disp_to_depth(ref["disp"], 0.1, max_depth)
        torch.testing.assert_close(scaled, ref[f"scaled_disp_min0.1_max{max_depth}"])
        torch.testing.assert_close(depth, ref[f"depth_min0.1_max{max_depth}"])


def test_identity_warp_is_exact_and_valid():
    g = torch.Generator().manual_seed(1)
    image = torch.rand(2, 3, 12, 16, generator=g)
    depth = 1 + torch.rand(2, 1, 12, 16, generator=g)
    K = geometry.scale_intrinsics(torch.tensor([[0.8, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]]), 12, 16).expand(2, 4, 4)
    grid = geometry.project(geometry.backproject(depth, torch.linalg.inv(K)), K, torch.eye(4).expand(2, 4, 4), 12, 16)
    assert geometry.valid_projection(grid).all()
    torch.testing.assert_close(geometry.sample(image, grid), image, atol=1e-5, rtol=0)


def test_reproject_shifts_image_by_expected_pixels():
    """A fronto-parallel plane at depth d and a sideways translation tx moves pixels by fx·tx/d."""
    height, width, fx, d = 10, 20, 10.0, 2.0
    K = torch.eye(4).unsqueeze(0)
    K[0, 0, 0], K[0, 1, 1], K[0, 0, 2], K[0, 1, 2] = fx, fx, width / 2, height / 2
    image = torch.arange(width, dtype=torch.float32).expand(1, 1, height, width).clone()
    T = torch.eye(4).unsqueeze(0)
    T[0, 0, 3] = 0.4  # points move +0.4 m in x: 2 pixels to the right in the source
    warped = geometry.reproject(image, torch.full((1, 1, height, width), d), T, K, torch.linalg.inv(K))
    torch.testing.assert_close(warped[..., :-2], image[..., :-2] + 2, atol=1e-4, rtol=0)
