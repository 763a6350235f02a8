"""Geometric consistency of reference depths with source depth maps (the forward-backward reprojection check).

For a reference pixel ``p = (u, v)`` with depth ``d`` and a source view:

1. lift ``p`` at depth ``d`` and project it into the source: pixel ``q``, depth ``z_q``;
2. sample the source depth map bilinearly at ``q``: ``d_q``;
3. lift ``q`` at ``d_q`` and project it back into the reference: pixel ``p'``, depth ``d'``;
4. ``psi = |p' - p|`` (pixels) and ``phi = |d' - d| / d``.

Convention: the transforms are ``src_P_ref`` / ``ref_P_src`` of :mod:`mvs.geometry`, mapping pixel-depth
coordinates ``(u d, v d, d, 1)`` of one camera to the other's, so no world coordinates (and no loss of float32
precision far from the world origin) enter the check. Pixel coordinates are pixel centres.

A source sample only counts when all four bilinear neighbours hold a valid depth (> 0, finite): interpolating
between a valid depth and a hole would invent a depth that was never estimated.
"""

from __future__ import annotations

import torch

from mvs.check import check_shapes
from mvs.geometry import sample_bilinear

# A bilinear sample of the validity mask is 1 when every neighbour is valid; float rounding of the weights
# keeps it within ~1e-7 of 1.
_ALL_NEIGHBOURS_VALID = 1.0 - 1e-4


def source_stack(src_depths: torch.Tensor) -> torch.Tensor:
    """Pack source depth maps with their validity masks for :func:`reprojection_errors`.

    Args:
        src_depths: (S, H, W) metric depth of S source views; <= 0 or non-finite marks "no depth".

    Returns:
        (S, 2, H, W): channel 0 the depth (0 where invalid), channel 1 the validity mask (1.0 or 0.0).
    """
    check_shapes([(src_depths, "S H W", "src_depths")])
    valid = torch.isfinite(src_depths) & (src_depths > 0)
    depth = torch.where(valid, src_depths, torch.zeros_like(src_depths))
    return torch.stack([depth, valid.to(src_depths.dtype)], dim=1)


def _apply(b_P_a: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """(S, 4, 4) pixel-depth transforms a -> b applied to (S, 3, N) or shared (3, N) pixel-depth points of a
    -> (S, 3, N) pixel-depth points of b."""
    return b_P_a[:, :3, :3] @ xyz + b_P_a[:, :3, 3:4]


def reprojection_errors(
    ref_uv: torch.Tensor,
    ref_depth: torch.Tensor,
    sources: torch.Tensor,
    src_P_ref: torch.Tensor,
    ref_P_src: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward-backward reprojection of N reference pixels through S source depth maps.

    Args:
        ref_uv: (N, 2) reference pixel coordinates ``(u, v)``.
        ref_depth: (N,) their depths, > 0.
        sources: (S, 2, Hs, Ws) source depths and validity from :func:`source_stack`.
        src_P_ref: (S, 4, 4) reference pixel-depth -> source pixel-depth coordinates.
        ref_P_src: (S, 4, 4) the inverse transforms.

    Returns:
        psi: (N, S) reprojection error in pixels, ``inf`` where the check is impossible (behind a camera,
        outside the source image, a hole in the source depth).
        phi: (N, S) relative depth error ``|d' - d| / d``, ``inf`` where impossible.
        depth_reproj: (N, S) the source's depth seen from the reference, ``d'`` (0 where impossible).
    """
    check_shapes(
        [
            (ref_uv, "N 2", "ref_uv"),
            (ref_depth, "N", "ref_depth"),
            (sources, "S 2 Hs Ws", "sources"),
            (src_P_ref, "S 4 4", "src_P_ref"),
            (ref_P_src, "S 4 4", "ref_P_src"),
        ]
    )
    dtype = sources.dtype
    uvd = torch.cat([ref_uv * ref_depth.unsqueeze(1), ref_depth.unsqueeze(1)], dim=1).t().to(dtype)  # (3, N)

    # Reference -> source.
    in_src = _apply(src_P_ref.to(dtype), uvd)  # (S, 3, N)
    z_src = in_src[:, 2]
    front = z_src > 0
    src_uv = in_src[:, :2] / torch.where(front, z_src, torch.ones_like(z_src)).unsqueeze(1)  # (S, 2, N)
    sampled = sample_bilinear(sources, src_uv.transpose(1, 2).unsqueeze(1))[:, :, 0]  # (S, 2, N)
    src_depth, src_valid = sampled[:, 0], sampled[:, 1]
    ok = front & (src_valid > _ALL_NEIGHBOURS_VALID)

    # Source -> reference.
    back = _apply(ref_P_src.to(dtype), torch.cat([src_uv * src_depth.unsqueeze(1), src_depth.unsqueeze(1)], dim=1))
    depth_reproj = back[:, 2]
    ok &= depth_reproj > 0
    reproj_uv = back[:, :2] / torch.where(ok, depth_reproj, torch.ones_like(depth_reproj)).unsqueeze(1)

    target = ref_uv.t().to(dtype)  # (2, N)
    # hypot of the two components: a norm over the middle axis of (S, 2, N) is many times slower on CPU.
    psi = torch.hypot(reproj_uv[:, 0] - target[0], reproj_uv[:, 1] - target[1])
    d = ref_depth.to(dtype).unsqueeze(0)
    phi = (depth_reproj - d).abs() / d
    inf = torch.full_like(psi, float("inf"))
    psi = torch.where(ok, psi, inf)
    phi = torch.where(ok, phi, inf)
    depth_reproj = torch.where(ok, depth_reproj, torch.zeros_like(depth_reproj))
    return psi.t(), phi.t(), depth_reproj.t()
