"""Geometry: projection round trips, plane-sweep warping on an analytic plane, depth hypotheses."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from plane_scene import plane_views

from mvs.errors import ShapeError
from mvs.geometry import (
    backproject,
    inverse_depth_hypotheses,
    pixel_grid,
    project,
    relative_projection,
    warp_to_reference,
)


def _smooth_plane_image(cam, size: tuple[int, int], plane_z: float) -> torch.Tensor:
    """(1, H, W) image of the plane z = plane_z (world) with a smooth analytic texture of world X, Y."""
    width, height = size
    rays = np.linalg.inv(cam.K) @ pixel_grid(height, width, dtype=torch.float64).numpy()
    rays_world = cam.world_T_cam[:3, :3] @ rays
    centre = cam.center
    t = (plane_z - centre[2]) / rays_world[2]
    X = centre[:, None] + rays_world * t
    value = np.sin(9.0 * X[0]) * np.cos(7.0 * X[1]) + 0.5 * np.sin(4.0 * X[0] + 5.0 * X[1])
    return torch.from_numpy(value.reshape(1, height, width))


def test_warping_a_fronto_parallel_plane_reproduces_the_reference() -> None:
    # The plane z = 2 in the reference frame; the source is shifted sideways and rotated slightly.
    _, cams, gt = plane_views([(0.0, 0.0, 0.0), (0.25, 0.05, 0.0)], yaws=[0.0, -3.0], size=(64, 48))
    assert np.allclose(gt, 2.0)
    ref = _smooth_plane_image(cams[0], (64, 48), 2.0)
    src = _smooth_plane_image(cams[1], (64, 48), 2.0).unsqueeze(0)
    T = torch.from_numpy(relative_projection(cams[1], cams[0])).unsqueeze(0)
    warped = warp_to_reference(src, T, torch.tensor([[2.0, 2.4]], dtype=torch.float64), (48, 64))
    assert warped.shape == (1, 1, 2, 48, 64)
    # Pixels whose plane point projects inside the source (a 1 px margin for the bilinear support).
    pts = backproject(torch.full((1, 48, 64), 2.0, dtype=torch.float64), torch.from_numpy(cams[0].K).unsqueeze(0),
                      torch.from_numpy(cams[0].world_T_cam).unsqueeze(0))
    uv, z = project(pts.reshape(1, 3, -1), torch.from_numpy(cams[1].projection()).unsqueeze(0))
    inside = ((uv[0, 0] > 1) & (uv[0, 0] < 62) & (uv[0, 1] > 1) & (uv[0, 1] < 46) & (z[0] > 0)).reshape(48, 64)
    assert inside.float().mean() > 0.6
    err_true = (warped[0, 0, 0] - ref[0]).abs()[inside]
    err_wrong = (warped[0, 0, 1] - ref[0]).abs()[inside]
    assert err_true.max() < 0.02, err_true.max()  # only bilinear interpolation error of a smooth texture
    assert err_wrong.mean() > 0.1


def test_warping_outside_the_source_is_zero() -> None:
    src = torch.ones(1, 2, 8, 8)
    T = torch.eye(4).unsqueeze(0)
    T[0, 0, 3] = 1000.0  # shift far to the right
    out = warp_to_reference(src, T, torch.tensor([[1.0]]), (8, 8))
    assert torch.all(out == 0)


def test_identity_transform_is_identity_warp() -> None:
    src = torch.rand(1, 3, 6, 10, dtype=torch.float64)
    out = warp_to_reference(src, torch.eye(4, dtype=torch.float64).unsqueeze(0),
                            torch.tensor([[1.0, 5.0]], dtype=torch.float64), (6, 10))
    assert torch.allclose(out[:, :, 0], src) and torch.allclose(out[:, :, 1], src)


def test_backproject_project_round_trip() -> None:
    _, cams, _ = plane_views([(0.0, 0.0, 0.0), (0.3, 0.0, 0.1)], size=(16, 12))
    depth = torch.rand(1, 12, 16, dtype=torch.float64) + 1.5
    cam = cams[1]
    pts = backproject(depth, torch.from_numpy(cam.K).unsqueeze(0), torch.from_numpy(cam.world_T_cam).unsqueeze(0))
    uv, z = project(pts.reshape(1, 3, -1), torch.from_numpy(cam.projection()).unsqueeze(0))
    assert torch.allclose(z.reshape(1, 12, 16), depth)
    assert torch.allclose(uv, pixel_grid(12, 16, dtype=torch.float64)[:2].unsqueeze(0), atol=1e-9)


def test_inverse_depth_hypotheses_are_uniform_in_inverse_depth() -> None:
    d = inverse_depth_hypotheses(torch.tensor([1.0, 2.0]), torch.tensor([10.0, 4.0]), 7)
    assert d.shape == (2, 7)
    assert torch.allclose(d[:, 0], torch.tensor([1.0, 2.0])) and torch.allclose(d[:, -1], torch.tensor([10.0, 4.0]))
    steps = torch.diff(1.0 / d.double(), dim=1)
    assert torch.allclose(steps, steps[:, :1].expand_as(steps), atol=1e-6)


def test_warp_shape_errors_name_the_argument() -> None:
    with pytest.raises(ShapeError, match="src_P_ref"):
        warp_to_reference(torch.zeros(1, 2, 4, 4), torch.eye(3).unsqueeze(0), torch.ones(1, 2), (4, 4))


def test_warp_gradcheck_float64() -> None:
    src = torch.rand(1, 1, 5, 6, dtype=torch.float64, requires_grad=True)
    T = torch.eye(4, dtype=torch.float64).unsqueeze(0)
    T[0, 0, 3] = 0.3
    depth = torch.tensor([[1.7]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda s: warp_to_reference(s, T, depth, (5, 6)), (src,))
