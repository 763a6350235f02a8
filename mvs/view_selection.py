"""Source-view selection: the colmap2mvsnet pair score from shared scene points.

For two views i and j, every point seen by both contributes

    G(theta) = exp(-(theta - theta0)^2 / (2 sigma^2)),  sigma = sigma1 if theta <= theta0 else sigma2,

where theta is the angle (degrees) at the point between the rays to the two camera centres. Small
angles (no parallax) are punished sharply, large ones (hard matching) gently; the score of a pair
is the sum over its shared points, so it also grows with the overlap.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mvs.check import check_shape, require
from mvs.errors import ConfigError
from mvs.io.cams import Camera
from mvs.io.pair import PairList

_CHUNK_ELEMENTS = 1 << 21


def visibility(
    cameras: Mapping[int, Camera],
    points: np.ndarray,
    image_sizes: Mapping[int, tuple[int, int]] | None = None,
) -> dict[int, np.ndarray]:
    """Which points each camera can see, ignoring occlusion: in front of it and inside its image.

    Args:
        cameras: view id -> camera.
        points: (N, 3) world points.
        image_sizes: view id -> (W, H). Missing views (or None) assume the principal point is the
            image centre, i.e. an image of (2 cx + 1) x (2 cy + 1) pixels (pixel centres at integers).

    Returns:
        view id -> (N,) bool.
    """
    check_shape(points, "N 3", "points")
    out = {}
    for vid, cam in cameras.items():
        if image_sizes is not None and vid in image_sizes:
            width, height = image_sizes[vid]
        else:
            width, height = 2.0 * cam.K[0, 2] + 1.0, 2.0 * cam.K[1, 2] + 1.0
        xyz = points @ cam.cam_T_world[:3, :3].T + cam.cam_T_world[:3, 3]
        z = xyz[:, 2]
        front = z > 1e-9
        uvw = xyz @ cam.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = uvw[:, 0] / z
            v = uvw[:, 1] / z
        inside = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        out[vid] = front & inside
    return out


def pair_score_matrix(
    cameras: Mapping[int, Camera],
    points: np.ndarray,
    visible: Mapping[int, np.ndarray] | None = None,
    theta0_deg: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
    *,
    image_sizes: Mapping[int, tuple[int, int]] | None = None,
) -> tuple[list[int], np.ndarray, np.ndarray]:
    """All pair scores (see the module docstring).

    Args:
        cameras: view id -> camera.
        points: (N, 3) world points.
        visible: view id -> (N,) bool, which points each view sees; None: :func:`visibility`.
        theta0_deg: preferred triangulation angle, degrees.
        sigma1, sigma2: spread below and above ``theta0_deg``, degrees.
        image_sizes: passed to :func:`visibility` when ``visible`` is None.

    Returns:
        ids: the V view ids, sorted; scores: (V, V) float64, symmetric, zero diagonal;
        shared: (V, V) int64 number of points both views see.

    Raises:
        ShapeError: points or a visibility mask of the wrong shape.
        ConfigError: no cameras, a missing visibility mask, or non-positive sigmas.
    """
    n = check_shape(points, "N 3", "points")["N"]
    require(len(cameras) > 0, ConfigError, "pair_scores: no cameras given")
    require(sigma1 > 0 and sigma2 > 0, ConfigError, f"pair_scores: sigmas must be > 0, got {sigma1}, {sigma2}")
    ids = sorted(cameras)
    if visible is None:
        visible = visibility(cameras, points, image_sizes)
    missing = [v for v in ids if v not in visible]
    require(not missing, ConfigError, f"pair_scores: no visibility mask for view(s) {missing}")
    for vid in ids:
        check_shape(visible[vid], f"{n}", f"visible[{vid}]")
    vis = np.stack([np.asarray(visible[v], dtype=bool) for v in ids])  # (V, N)
    centres = np.stack([cameras[v].center for v in ids])  # (V, 3)
    pts = np.asarray(points, dtype=np.float64)
    V = len(ids)
    scores = np.zeros((V, V))
    shared = np.zeros((V, V), dtype=np.int64)
    for i in range(V - 1):
        sel = np.nonzero(vis[i])[0]
        if sel.size == 0:
            continue
        row = np.zeros(V - 1 - i)
        count = np.zeros(V - 1 - i, dtype=np.int64)
        chunk = max(1, _CHUNK_ELEMENTS // (V - i))  # bound the (views, points, 3) temporaries
        for start in range(0, sel.size, chunk):
            part = sel[start : start + chunk]
            rays = centres[i:, None, :] - pts[part][None]  # (V - i, n, 3) from the points to the centres
            rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-12)
            cos = np.clip(np.einsum("vnk,nk->vn", rays[1:], rays[0]), -1.0, 1.0)
            theta = np.degrees(np.arccos(cos))
            sigma = np.where(theta <= theta0_deg, sigma1, sigma2)
            weight = np.exp(-((theta - theta0_deg) ** 2) / (2.0 * sigma**2))
            both = vis[i + 1 :, part]
            row += np.sum(np.where(both, weight, 0.0), axis=1)
            count += both.sum(axis=1)
        scores[i, i + 1 :] = row
        scores[i + 1 :, i] = row
        shared[i, i + 1 :] = count
        shared[i + 1 :, i] = count
    return ids, scores, shared


def pair_scores(
    cameras: Mapping[int, Camera],
    points: np.ndarray,
    visible: Mapping[int, np.ndarray] | None = None,
    num_src: int = 10,
    theta0_deg: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
    *,
    image_sizes: Mapping[int, tuple[int, int]] | None = None,
) -> PairList:
    """Best source views of every view, by the colmap2mvsnet score.

    Args:
        cameras: view id -> camera.
        points: (N, 3) world points (e.g. sparse SfM points or samples of the surface).
        visible: view id -> (N,) bool of the points each view sees (e.g. SfM tracks or a depth test);
            None: points in front of both cameras and inside both images (no occlusion test).
        num_src: at most this many sources per view.
        theta0_deg, sigma1, sigma2: the score's parameters, degrees.
        image_sizes: view id -> (W, H), used only when ``visible`` is None.

    Returns:
        view id -> [(source id, score), ...] best first (ties by id), only views sharing at least
        one point with the reference; a view sharing none gets an empty list.
    """
    require(num_src >= 1, ConfigError, f"pair_scores: num_src must be >= 1, got {num_src}")
    ids, scores, shared = pair_score_matrix(
        cameras, points, visible, theta0_deg, sigma1, sigma2, image_sizes=image_sizes
    )
    pairs: PairList = {}
    for i, ref in enumerate(ids):
        candidates = [j for j in range(len(ids)) if j != i and shared[i, j] > 0]
        best = sorted(candidates, key=lambda j: (-scores[i, j], ids[j]))[:num_src]
        pairs[ref] = [(ids[j], float(scores[i, j])) for j in best]
    return pairs
