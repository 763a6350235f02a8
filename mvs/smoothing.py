"""Edge-aware smoothing of a depth map: confidence-weighted least squares guided by the reference image.

The network decides each pixel on its own once the cost volume is regularised; where the matching has no
evidence (weak texture, pixels no source sees, reflections) its winner is a guess, and its confidence says
so. This step keeps what the network is sure of and fills the rest from confident neighbours on the same
surface: it minimises, over the fractional plane index x (linear in inverse depth, so planes stay planes
under the smoothness),

    sum_i c_i (x_i - y_i)^2  +  lambda * sum_{i~j} w_ij (x_i - x_j)^2

where y is the network's refined plane index, c_i = conf_i^2 where the confidence reaches ``min_confidence``
and 0 below it (such a pixel only takes its neighbours' values), and w_ij = exp(-|I_i - I_j|^2 / (2 sigma^2))
over the 4-neighbours of the reference image I (RGB, 0..255): the smoothness stops at colour edges. This is
the weighted-least-squares filter (Farbman et al., SIGGRAPH 2008) with a confidence data term, the form of
the fast bilateral solver's problem (Barron and Poole, ECCV 2016) on the pixel grid. Pixels whose confidence
reaches ``keep_confidence`` keep the network's value exactly (what the fusion keeps is left as the network gave
it); the others take the solution. The normal equations
(C + lambda L_w) x = C y are solved by conjugate gradients with a Jacobi preconditioner, in float64, batched,
on the device of the inputs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F  # noqa: N812

from mvs import params
from mvs.check import check_shape, check_shapes

_COARSEST = 16
"""Coarse to fine stops at images whose shorter side is under twice this."""
_FLOOR = 1e-6
"""Data weight of a pixel below ``min_confidence``: keeps the system definite where a region of such
pixels is closed off by colour edges (it then keeps the network's values)."""


@dataclass(frozen=True)
class SmoothingOptions:
    """The settings of :func:`smooth_index` (each a :class:`mvs.params.Param`: default, range and meaning there).

    Attributes:
        lam: weight of the smoothness term against the data term.
        sigma: colour difference (0..255 levels, Euclidean over RGB) at which a neighbour's weight is exp(-1/2).
        min_confidence: confidence below which a pixel's own depth is ignored.
        keep_confidence: confidence from which a pixel keeps the network's depth exactly (above 1: none does).
        max_iterations / tolerance: conjugate gradients stop, at each level of the coarse-to-fine
            solution, after this many iterations or when the preconditioned residual norm falls under
            ``tolerance`` times that of the right-hand side.
    """

    lam: float = params.SMOOTHING_LAMBDA.default
    sigma: float = params.SMOOTHING_SIGMA.default
    min_confidence: float = params.SMOOTHING_MIN_CONFIDENCE.default
    keep_confidence: float = params.SMOOTHING_KEEP_CONFIDENCE.default
    max_iterations: int = 1000
    tolerance: float = 1e-6


def edge_weights(image: torch.Tensor, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbour weights exp(-|I_i - I_j|^2 / (2 sigma^2)) of an image.

    Args:
        image: (B, H, W, 3) RGB, 0..255 (any real dtype).

    Returns:
        (B, H, W - 1) weights between each pixel and its right neighbour, (B, H - 1, W) with the one below,
        float64.
    """
    check_shape(image, "B H W 3", "image")
    img = image.to(torch.float64)
    scale = -1.0 / (2.0 * sigma * sigma)
    wx = torch.exp(((img[:, :, 1:] - img[:, :, :-1]) ** 2).sum(-1) * scale)
    wy = torch.exp(((img[:, 1:] - img[:, :-1]) ** 2).sum(-1) * scale)
    return wx, wy


def _laplacian(x: torch.Tensor, wx: torch.Tensor, wy: torch.Tensor) -> torch.Tensor:
    """L_w x of the weighted 4-neighbour graph: (B, H, W)."""
    out = torch.zeros_like(x)
    dx = wx * (x[:, :, 1:] - x[:, :, :-1])
    out[:, :, 1:] += dx
    out[:, :, :-1] -= dx
    dy = wy * (x[:, 1:] - x[:, :-1])
    out[:, 1:] += dy
    out[:, :-1] -= dy
    return out


def data_weights(confidence: torch.Tensor, min_confidence: float) -> torch.Tensor:
    """(B, H, W) float64 data weights c = conf^2 where conf >= min_confidence, a tiny floor elsewhere."""
    conf = confidence.to(torch.float64)
    return torch.where(conf >= min_confidence, conf * conf, torch.zeros_like(conf)).clamp(min=_FLOOR)


def smooth_index(
    index: torch.Tensor, confidence: torch.Tensor, image: torch.Tensor, options: SmoothingOptions | None = None
) -> torch.Tensor:
    """The edge-aware, confidence-weighted least-squares solution of a (fractional) plane-index map.

    Args:
        index: (B, H, W) fractional plane index (or any map linear in inverse depth).
        confidence: (B, H, W) confidence in [0, 1] of each pixel's index.
        image: (B, H, W, 3) the reference image, RGB 0..255.
        options: the settings (default: the parameters' defaults).

    Returns:
        (B, H, W) float64 smoothed index; ``index`` itself where the confidence reaches ``keep_confidence``,
        and everywhere with ``lam`` 0.
    """
    options = options or SmoothingOptions()
    check_shapes([(index, "B H W", "index"), (confidence, "B H W", "confidence"), (image, "B H W 3", "image")])
    y = index.to(torch.float64)
    if options.lam == 0:
        return y
    x = _solve(y, data_weights(confidence, options.min_confidence), image.to(torch.float64), options)
    return torch.where(confidence.to(torch.float64) >= options.keep_confidence, y, x)


def _solve(y: torch.Tensor, c: torch.Tensor, image: torch.Tensor, options: SmoothingOptions) -> torch.Tensor:
    """(C + lam L_w) x = C y by preconditioned conjugate gradients, started from the solution of the same
    problem at half the resolution (coarse to fine: the smooth part of the error, which conjugate gradients
    remove slowest, is removed at the coarse level): (B, H, W) float64."""
    B, H, W = y.shape
    if min(H, W) >= 2 * _COARSEST:
        h, w = H // 2 * 2, W // 2 * 2
        pool = lambda t: F.avg_pool2d(t[:, None, :h, :w], 2)[:, 0]  # noqa: E731
        c_half = pool(c)
        y_half = pool(c * y) / c_half
        image_half = F.avg_pool2d(image[:, :h, :w].permute(0, 3, 1, 2), 2).permute(0, 2, 3, 1)
        # A coarse pixel stands for four: the data term weighs four times the smoothness of the same image.
        coarse = _solve(y_half, c_half, image_half, replace(options, lam=options.lam / 4))
        start = F.interpolate(coarse[:, None], size=(H, W), mode="bilinear", align_corners=False)[:, 0]
    else:
        start = y
    return _conjugate_gradients(y, c, image, options, start)


def _conjugate_gradients(
    y: torch.Tensor, c: torch.Tensor, image: torch.Tensor, options: SmoothingOptions, start: torch.Tensor
) -> torch.Tensor:
    wx, wy = edge_weights(image, options.sigma)
    wx, wy = options.lam * wx, options.lam * wy
    diag = c.clone()
    diag[:, :, 1:] += wx
    diag[:, :, :-1] += wx
    diag[:, 1:] += wy
    diag[:, :-1] += wy

    def apply(x: torch.Tensor) -> torch.Tensor:
        return c * x + _laplacian(x, wx, wy)

    b = c * y
    x = start.clone()
    r = b - apply(x)
    z = r / diag
    p = z.clone()
    rz = (r * z).sum((1, 2), keepdim=True)
    stop = (b * b / diag).sum((1, 2), keepdim=True).sqrt() * options.tolerance
    # Each image of the batch stops at its own tolerance (a converged one is frozen: alpha 0), so that an
    # image's result does not depend on the others in its batch.
    for _ in range(options.max_iterations):
        active = rz.clamp(min=0).sqrt() > stop
        if not bool(active.any()):
            break
        ap = apply(p)
        pap = (p * ap).sum((1, 2), keepdim=True)
        alpha = torch.where(active & (pap > 0), rz / pap.clamp(min=1e-300), torch.zeros_like(pap))
        x = x + alpha * p
        r = r - alpha * ap
        z = r / diag
        rz_next = (r * z).sum((1, 2), keepdim=True)
        beta = torch.where(rz > 0, rz_next / rz.clamp(min=1e-300), torch.zeros_like(rz))
        p = z + beta * p
        rz = rz_next
    return x
