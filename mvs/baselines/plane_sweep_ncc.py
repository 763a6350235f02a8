"""Plane-sweep stereo with windowed normalised cross-correlation: the classical reference.

For a reference view and its best source views (``pair.txt`` order), fronto-parallel planes are swept
uniformly in inverse depth over the reference camera's depth range. Each source image (grayscale) is
warped onto every plane, a ``window x window`` NCC against the reference is computed with box filters,
and the scores of the sources are aggregated per pixel and plane by the mean of the ``best_k`` highest
valid ones (occlusion-robust: a view that does not see the point does not drag the score down).
Winner-take-all over planes, then an optional parabola through the winner and its two neighbours
refines the depth below the plane spacing (in inverse depth, where the planes are uniform).

Convention: integer pixel coordinates are pixel centres (see :mod:`mvs.geometry`). A source sample is
valid when its whole bilinear footprint lies inside the source image and in front of the camera; an NCC
score is valid only when every sample of its window is valid. Invalid scores are ``-inf`` and never win;
a pixel with no valid score at any plane gets depth 0 ("no estimate") and confidence 0.

Confidence is the winning aggregated NCC score clipped to [0, 1] (a negative correlation carries no
confidence).

Cost: the score volume is never stored (an online winner-take-all keeps (H, W) maps); planes are processed
in chunks of bounded size and window sums are running sums, O(1) per pixel whatever the window. A 640x480
view with 256 planes and 4 sources takes about 30 s on one CPU thread.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mvs.check import check_shape, require
from mvs.device import resolve_device
from mvs.errors import ConfigError, SceneError
from mvs.geometry import inverse_depth_hypotheses, relative_projection, warp_to_reference
from mvs.io.cams import Camera, write_cam
from mvs.io.layout import VIEW_DIRS, view_done, view_files
from mvs.io.pfm import write_pfm
from mvs.params import NUM_DEPTH
from mvs.scene import DEFAULT_DIVISOR, Scene, prepare_view

# Variance floor (intensities in [0, 1]): a window whose standard deviation is well below one grey level
# correlates with nothing instead of amplifying noise.
VARIANCE_EPS = 1e-4
# A warped sample is valid when at least this share of its bilinear weight fell inside the source.
FOOTPRINT_INSIDE = 1.0 - 1e-4
# Default bound on planes x pixels processed at once: small chunks stay in CPU caches (about 20 MB of
# temporaries per source); an accelerator wants large ones to fill it.
CPU_CHUNK_ELEMENTS = 1 << 18
ACCELERATOR_CHUNK_ELEMENTS = 1 << 22

_LUMA = (0.299, 0.587, 0.114)


def grayscale(image: np.ndarray, name: str = "image") -> torch.Tensor:
    """Rec. 601 luma of an RGB image, scaled to [0, 1].

    Args:
        image: (H, W, 3) uint8 RGB.

    Returns:
        (H, W) float32 tensor.
    """
    check_shape(image, "H W 3", name)
    require(image.dtype == np.uint8, ConfigError, f"{name}: expected a uint8 RGB image, got dtype {image.dtype}")
    rgb = torch.from_numpy(np.array(image, dtype=np.float32))  # a copy: the caller's array may be read-only
    return (rgb @ torch.tensor(_LUMA, dtype=torch.float32)) / 255.0


def _box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window x window`` neighbourhood, shrunk at the image border.

    Running sums (cumsum along W, then along H) cost O(1) per pixel whatever the window; each pass is
    normalised to a mean before the next, so the float32 sums stay small (<= H or W) and precise.

    Args:
        x: (N, C, H, W).

    Returns:
        (N, C, H, W).
    """
    height, width = x.shape[-2:]
    rows = _window_sum(x, window, dim=-1) / _window_count(width, window, x).view(1, 1, 1, width)
    return _window_sum(rows, window, dim=-2) / _window_count(height, window, x).view(1, 1, height, 1)


def _window_sum(x: torch.Tensor, window: int, dim: int) -> torch.Tensor:
    """Sum over ``window`` consecutive entries centred on each one along ``dim`` (-1 or -2), zeros outside."""
    half = window // 2
    pad = (half + 1, half, 0, 0) if dim == -1 else (0, 0, half + 1, half)
    running = F.pad(x, pad).cumsum(dim)
    size = running.shape[dim]
    return running.narrow(dim, window, size - window) - running.narrow(dim, 0, size - window)


def _window_count(length: int, window: int, like: torch.Tensor) -> torch.Tensor:
    """(length,) number of entries of each centred window that fall inside ``0 .. length - 1``."""
    half = window // 2
    index = torch.arange(length, device=like.device)
    return ((index + half).clamp(max=length - 1) - (index - half).clamp(min=0) + 1).to(like.dtype)


def _aggregate_best_k(scores: torch.Tensor, best_k: int) -> torch.Tensor:
    """Mean of the ``best_k`` highest finite scores over the source axis; ``-inf`` where none is finite.

    Args:
        scores: (S, D, H, W) per-source scores, ``-inf`` where invalid.

    Returns:
        (D, H, W).
    """
    k = min(best_k, scores.shape[0])
    top = torch.topk(scores, k, dim=0).values if k < scores.shape[0] else scores
    finite = torch.isfinite(top)
    count = finite.sum(dim=0)
    total = torch.where(finite, top, torch.zeros_like(top)).sum(dim=0)
    return torch.where(count > 0, total / count.clamp(min=1), torch.full_like(total, -math.inf))


class _RunningWinner:
    """Online winner-take-all over planes that also keeps the scores of the winner's two neighbours.

    The score volume is never stored: chunks of planes arrive in order and only (H, W) maps are kept.
    """

    def __init__(self, height: int, width: int, device: torch.device) -> None:
        shape = (height, width)
        self.best = torch.full(shape, -math.inf, device=device)
        self.index = torch.full(shape, -1, dtype=torch.long, device=device)
        self.left = torch.full(shape, -math.inf, device=device)
        self.right = torch.full(shape, -math.inf, device=device)
        self._last = torch.full(shape, -math.inf, device=device)
        self._next_plane = 0

    def update(self, scores: torch.Tensor) -> None:
        """Feed the aggregated scores of the next planes.

        Args:
            scores: (Dc, H, W) scores of planes ``next_plane .. next_plane + Dc - 1``.
        """
        first, count = self._next_plane, scores.shape[0]
        # The previous winner sat on the last plane of the previous chunk: its right neighbour is here.
        pending = self.index == first - 1
        self.right = torch.where(pending, scores[0], self.right)

        chunk_best, chunk_arg = scores.max(dim=0)
        padded = torch.cat([self._last.unsqueeze(0), scores, torch.full_like(scores[:1], -math.inf)], dim=0)
        left = padded.gather(0, chunk_arg.unsqueeze(0)).squeeze(0)
        right = padded.gather(0, (chunk_arg + 2).unsqueeze(0)).squeeze(0)
        better = chunk_best > self.best
        self.best = torch.where(better, chunk_best, self.best)
        self.index = torch.where(better, chunk_arg + first, self.index)
        self.left = torch.where(better, left, self.left)
        self.right = torch.where(better, right, self.right)
        self._last = scores[-1]
        self._next_plane = first + count

    def subplane_offset(self) -> torch.Tensor:
        """(H, W) offset in [-0.5, 0.5] planes of the parabola's vertex; 0 where a neighbour is missing."""
        left, best, right = self.left, self.best, self.right
        curvature = left - 2.0 * best + right
        ok = torch.isfinite(left) & torch.isfinite(right) & torch.isfinite(best) & (curvature < 0)
        safe = torch.where(ok, curvature, torch.full_like(curvature, -1.0))
        offset = 0.5 * (left - right) / safe
        return torch.where(ok, offset.clamp(-0.5, 0.5), torch.zeros_like(offset))


def check_ncc_params(num_depth: int, window: int, best_k: int, num_src: int = 1) -> None:
    """Refuse out-of-range sweep parameters (so that a long run fails before it starts).

    Raises:
        ConfigError: naming the parameter and its value.
    """
    require(num_depth >= 2, ConfigError, f"ncc: num_depth must be >= 2, got {num_depth}")
    require(window >= 3 and window % 2 == 1, ConfigError, f"ncc: window must be odd and >= 3, got {window}")
    require(best_k >= 1, ConfigError, f"ncc: best_k must be >= 1, got {best_k}")
    require(num_src >= 1, ConfigError, f"ncc: num_src must be >= 1, got {num_src}")


def ncc_depth(
    ref_image: np.ndarray,
    src_images: Sequence[np.ndarray],
    ref_cam: Camera,
    src_cams: Sequence[Camera],
    num_depth: int = NUM_DEPTH.default,
    window: int = 7,
    best_k: int = 2,
    *,
    refine: bool = True,
    device: str | torch.device = "auto",
    chunk_elements: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the reference view by plane-sweep NCC against its source views.

    Args:
        ref_image: (H, W, 3) uint8 RGB reference image.
        src_images: S >= 1 source images, each (Hs, Ws, 3) uint8 RGB (sizes may differ).
        ref_cam: camera of the reference image (at its resolution); its depth range bounds the sweep.
        src_cams: S cameras of the source images, at their resolutions.
        num_depth: number of planes D >= 2, uniform in inverse depth.
        window: odd NCC window side, >= 3.
        best_k: number of best source scores averaged per pixel and plane, >= 1 (all sources if S < best_k).
        refine: fit a parabola through the winning plane and its neighbours for sub-plane depth.
        device: torch device for the sweep, or "auto" (CUDA when available).
        chunk_elements: bound on planes x pixels processed at once (memory is linear in it); None for a
            default that suits the device.

    Returns:
        depth: (H, W) float32 metric z-depth, 0 where no plane had a valid score.
        confidence: (H, W) float32 winning score clipped to [0, 1], 0 where depth is 0.

    Raises:
        ConfigError: a parameter out of range or mismatched lists.
        ShapeError: an image that is not (H, W, 3).
    """
    require(len(src_images) >= 1, ConfigError, "ncc_depth: needs at least one source image, got none")
    require(
        len(src_images) == len(src_cams),
        ConfigError,
        f"ncc_depth: {len(src_images)} source images but {len(src_cams)} source cameras",
    )
    check_ncc_params(num_depth, window, best_k)
    device = resolve_device(device) if isinstance(device, str) else device
    if chunk_elements is None:
        chunk_elements = CPU_CHUNK_ELEMENTS if device.type == "cpu" else ACCELERATOR_CHUNK_ELEMENTS
    require(chunk_elements >= 1, ConfigError, f"ncc: chunk_elements must be >= 1, got {chunk_elements}")

    with torch.inference_mode():
        ref = grayscale(ref_image, "ref_image").to(device)
        H, W = ref.shape
        ref4 = ref.view(1, 1, H, W)
        ref_stats = _box_mean(torch.cat([ref4, ref4 * ref4], dim=1), window)
        ref_mean = ref_stats[:, 0]  # (1, H, W)
        ref_var = (ref_stats[:, 1] - ref_mean * ref_mean).clamp(min=0.0)

        sources = []
        for i, (image, cam) in enumerate(zip(src_images, src_cams, strict=True)):
            gray = grayscale(image, f"src_images[{i}]").to(device)
            feat = torch.stack([gray, torch.ones_like(gray)]).unsqueeze(0)  # (1, 2, Hs, Ws): value, footprint
            src_P_ref = torch.from_numpy(relative_projection(cam, ref_cam)).to(device).unsqueeze(0)  # (1, 4, 4)
            sources.append((feat, src_P_ref))

        dmin = torch.tensor([ref_cam.depth_min], dtype=torch.float64, device=device)
        dmax = torch.tensor([ref_cam.depth_max], dtype=torch.float64, device=device)
        planes = inverse_depth_hypotheses(dmin, dmax, num_depth)  # (1, D) float64, near to far

        winner = _RunningWinner(H, W, device)
        per_chunk = max(1, chunk_elements // (H * W))
        for start in range(0, num_depth, per_chunk):
            depths = planes[:, start : start + per_chunk]  # (1, Dc)
            scores = torch.stack(
                [_source_ncc(feat, P, depths, ref4, ref_mean, ref_var, window) for feat, P in sources]
            )  # (S, Dc, H, W)
            winner.update(_aggregate_best_k(scores, best_k))

        found = winner.index >= 0
        inv_planes = 1.0 / planes[0]  # (D,) uniform
        index = winner.index.clamp(min=0)
        inv_depth = inv_planes[index]
        if refine:
            inv_depth = inv_depth + winner.subplane_offset().double() * (inv_planes[1] - inv_planes[0])
        depth = torch.where(found, 1.0 / inv_depth, torch.zeros_like(inv_depth)).float()
        confidence = torch.where(found, winner.best.clamp(0.0, 1.0), torch.zeros_like(winner.best))
        return depth.cpu().numpy(), confidence.float().cpu().numpy()


def _source_ncc(
    feat: torch.Tensor,
    src_P_ref: torch.Tensor,
    depths: torch.Tensor,
    ref4: torch.Tensor,
    ref_mean: torch.Tensor,
    ref_var: torch.Tensor,
    window: int,
) -> torch.Tensor:
    """Window NCC of one source warped onto some planes.

    Args:
        feat: (1, 2, Hs, Ws) source grayscale and a constant-one footprint channel.
        src_P_ref: (1, 4, 4) float64 reference pixel-depth -> source pixel-depth.
        depths: (1, Dc) plane depths.
        ref4: (1, 1, H, W) reference grayscale.
        ref_mean, ref_var: (1, H, W) window mean and variance of the reference.

    Returns:
        (Dc, H, W) NCC in [-1, 1], ``-inf`` where any sample of the window is invalid.
    """
    H, W = ref4.shape[-2:]
    warped = warp_to_reference(feat, src_P_ref, depths, (H, W))[0]  # (2, Dc, H, W)
    value = warped[0].unsqueeze(1)  # (Dc, 1, H, W)
    inside = (warped[1] >= FOOTPRINT_INSIDE).to(value.dtype).unsqueeze(1)
    stats = _box_mean(torch.cat([value, value * value, value * ref4, inside], dim=1), window)  # (Dc, 4, H, W)
    mean, mean_sq, mean_cross, inside_share = stats.unbind(dim=1)
    var = (mean_sq - mean * mean).clamp(min=0.0)
    cov = mean_cross - mean * ref_mean
    ncc = cov / torch.sqrt((var + VARIANCE_EPS) * (ref_var + VARIANCE_EPS))
    return torch.where(inside_share >= 1.0 - 1e-6, ncc, torch.full_like(ncc, -math.inf))


@dataclass(frozen=True)
class NCCView:
    """The NCC estimate of one view.

    Attributes:
        view_id: the reference view.
        depth: (H, W) float32 metric depth, 0 where there is no estimate.
        confidence: (H, W) float32 in [0, 1].
        camera: the reference camera at the depth map's resolution.
        seconds: wall time of the view (preparing its images and the sweep).
    """

    view_id: int
    depth: np.ndarray
    confidence: np.ndarray
    camera: Camera
    seconds: float


class _PreparedViews:
    """Images and cameras at working resolution, prepared once per scene (a view is a source many times)."""

    def __init__(self, scene: Scene, max_dim: int, divisor: int) -> None:
        self._scene, self._max_dim, self._divisor = scene, max_dim, divisor
        self._cache: dict[int, tuple[np.ndarray, Camera]] = {}

    def __call__(self, view_id: int) -> tuple[np.ndarray, Camera]:
        if view_id not in self._cache:
            self._cache[view_id] = prepare_view(self._scene, view_id, self._max_dim, self._divisor)
        return self._cache[view_id]


def ncc_view(
    scene: Scene,
    view_id: int,
    num_depth: int = NUM_DEPTH.default,
    max_dim: int = 640,
    *,
    num_src: int = 4,
    window: int = 7,
    best_k: int = 2,
    divisor: int = DEFAULT_DIVISOR,
    refine: bool = True,
    device: str | torch.device = "auto",
    prepared: Callable[[int], tuple[np.ndarray, Camera]] | None = None,
) -> NCCView:
    """Plane-sweep NCC depth of one view of a scene, against its ``num_src`` best sources from pair.txt.

    Args:
        scene: a loaded scene.
        view_id: the reference view.
        num_depth, window, best_k, refine, device: see :func:`ncc_depth`.
        max_dim, divisor: the resolution policy of :func:`mvs.scene.prepare_view`.
        num_src: how many of the best source views to use, >= 1.
        prepared: a cache returning ``prepare_view`` results by id (the scene-level loop passes one).

    Raises:
        SceneError: the view is unknown or has no source view.
        ConfigError: a parameter out of range.
    """
    check_ncc_params(num_depth, window, best_k, num_src)
    sources = [sid for sid in scene.view(view_id).source_ids if sid in scene.views][:num_src]
    require(bool(sources), SceneError, f"{scene.root}: view {view_id} has no source view in pair.txt")
    get = prepared if prepared is not None else _PreparedViews(scene, max_dim, divisor)
    started = time.perf_counter()
    ref_image, ref_cam = get(view_id)
    src = [get(sid) for sid in sources]
    depth, confidence = ncc_depth(
        ref_image,
        [image for image, _ in src],
        ref_cam,
        [cam for _, cam in src],
        num_depth,
        window,
        best_k,
        refine=refine,
        device=device,
    )
    return NCCView(view_id, depth, confidence, ref_cam, time.perf_counter() - started)


def ncc_views(
    scene: Scene,
    num_depth: int = NUM_DEPTH.default,
    max_dim: int = 640,
    *,
    views: Iterable[int] | None = None,
    num_src: int = 4,
    window: int = 7,
    best_k: int = 2,
    divisor: int = DEFAULT_DIVISOR,
    refine: bool = True,
    device: str | torch.device = "auto",
) -> Iterable[NCCView]:
    """NCC estimates of the scene's views (all, in id order, unless ``views`` names some), one at a time."""
    prepared = _PreparedViews(scene, max_dim, divisor)
    for view_id in sorted(scene.views) if views is None else list(views):
        yield ncc_view(
            scene,
            view_id,
            num_depth,
            max_dim,
            num_src=num_src,
            window=window,
            best_k=best_k,
            divisor=divisor,
            refine=refine,
            device=device,
            prepared=prepared,
        )


def ncc_reconstruct(
    scene: Scene,
    out_dir: str | os.PathLike,
    num_depth: int = NUM_DEPTH.default,
    max_dim: int = 640,
    *,
    views: Iterable[int] | None = None,
    num_src: int = 4,
    window: int = 7,
    best_k: int = 2,
    divisor: int = DEFAULT_DIVISOR,
    refine: bool = True,
    device: str | torch.device = "auto",
    skip_existing: bool = True,
) -> list[int]:
    """Write NCC depth maps in the engine's layout: ``depths/``, ``confidence/`` and ``cams/`` under out_dir.

    Files are ``depths/{id:08d}.pfm``, ``confidence/{id:08d}.pfm`` and ``cams/{id:08d}_cam.txt`` (the camera at
    the depth map's resolution). Each file is written atomically, the depth map last; with ``skip_existing``
    (the engine's resume rule) a view whose three files exist is not recomputed.

    Returns:
        The ids of the views computed (not the skipped ones).
    """
    out = Path(out_dir)
    for sub in VIEW_DIRS:
        (out / sub).mkdir(parents=True, exist_ok=True)
    wanted = sorted(scene.views) if views is None else list(views)
    if skip_existing:
        wanted = [v for v in wanted if not view_done(out, v)]
    done = []
    for est in ncc_views(
        scene,
        num_depth,
        max_dim,
        views=wanted,
        num_src=num_src,
        window=window,
        best_k=best_k,
        divisor=divisor,
        refine=refine,
        device=device,
    ):
        depth_path, confidence_path, cam_path = view_files(out, est.view_id)
        write_cam(cam_path, est.camera, num_depth)
        write_pfm(confidence_path, est.confidence)
        write_pfm(depth_path, est.depth)
        done.append(est.view_id)
    return done
