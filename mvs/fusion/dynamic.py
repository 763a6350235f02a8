"""Which reference pixels survive fusion: the three filtering modes and their thresholds (paper §3.5).

Every mode looks at the same two numbers per reference pixel and source view, computed by
:mod:`mvs.fusion.consistency`: the reprojection error ``psi`` in pixels and the relative depth error ``phi``.

- ``nr2`` (NR2-Net, the default): dynamic consistency with a dynamic probability threshold. For a level
  ``mu`` in ``mu_min .. mu_max`` a source view is *consistent* when ``psi < epsilon(mu) = mu / 4`` and
  ``phi < eta(mu) = mu / 1300``. A pixel is kept when, for some ``mu``, at least ``mu`` source views are
  consistent at that level **and** its confidence is above ``tau(mu) = 0.6 * exp((mu - 10) / 8)``.
- ``d2hc`` (D2HC-RMVSNet): the same dynamic consistency with one fixed probability threshold (0.35).
- ``fixed`` (MVSNet): a view is consistent when ``psi < 1 px`` and ``phi < 0.01``; a pixel is kept when at
  least 3 views are consistent and its confidence is above 0.8. These are the values of the MVSNet
  evaluation script (``eval.py``: ``dist < 1``, ``relative_depth_diff < 0.01``, ``geo_mask_sum >= 3``,
  ``confidence > 0.8``), the classic baseline learned-MVS papers compare against.

The count rule: the paper writes ``|S| > mu``; D2HC-RMVSNet's released fusion code tests ``count >= mu``.
We use **``count >= mu``** ("at least mu views"): with the usual ten source views the paper's strict reading
would make the level ``mu = 10`` unreachable, and ``>=`` is what the released reference code (D2HC's, on which
NR2-Net builds) does. ``tests/test_fusion.py`` pins this exactly (a pixel consistent in exactly ``mu`` views is
kept when its confidence is just above ``tau(mu)`` and dropped just below).

The reference pixel's fused depth averages its own depth with the reprojected depths of the views that made
it pass: for the dynamic modes, the views consistent at the *largest* level ``mu`` at which the pixel passes
(the widest set that is still guaranteed consistent); for ``fixed``, the views passing the fixed thresholds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mvs.check import check_shapes, require
from mvs.errors import ConfigError
from mvs.params import FUSION_MODES, FusionMode


@dataclass(frozen=True)
class FusionParams:
    """Every setting of depth-map fusion. Defaults reproduce NR2-Net.

    Attributes:
        mode: ``"nr2"`` (dynamic consistency + dynamic probability), ``"d2hc"`` (dynamic consistency + fixed
            probability ``d2hc_prob``) or ``"fixed"`` (MVSNet thresholds ``fixed_*``).
        mu_min, mu_max: range of consistency levels ``mu`` of the dynamic modes (paper: 2 .. 10).
        eps_per_mu: reprojection threshold per level, px: ``epsilon(mu) = mu * eps_per_mu`` (paper: 1/4).
        eta_per_mu: relative depth threshold per level: ``eta(mu) = mu * eta_per_mu`` (paper: 1/1300).
        tau0, tau_scale: dynamic probability threshold ``tau(mu) = tau0 * exp((mu - mu_max) / tau_scale)``
            (paper: 0.6 and 8 with ``mu_max = 10``).
        d2hc_prob: fixed probability threshold of the ``d2hc`` mode (D2HC-RMVSNet on DTU: 0.35).
        fixed_reproj_px, fixed_rel_depth, fixed_prob, fixed_min_views: the ``fixed`` mode's thresholds
            (MVSNet: 1 px, 0.01, 0.8, at least 3 views).
        num_src: at most this many source views per reference, best first from the pair list (paper: 10).
        voxel_size: if set, average the fused points per cubic voxel of this edge (scene units).
        normals: estimate per-point normals (k nearest neighbours), oriented towards the cameras.
        normals_knn: neighbours used for the normals.
        pixel_chunk: reference pixels checked at once; memory is O(pixel_chunk * num_src).
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
    """

    mode: FusionMode = "nr2"
    mu_min: int = 2
    mu_max: int = 10
    eps_per_mu: float = 0.25
    eta_per_mu: float = 1.0 / 1300.0
    tau0: float = 0.6
    tau_scale: float = 8.0
    d2hc_prob: float = 0.35
    fixed_reproj_px: float = 1.0
    fixed_rel_depth: float = 0.01
    fixed_prob: float = 0.8
    fixed_min_views: int = 3
    num_src: int = 10
    voxel_size: float | None = None
    normals: bool = False
    normals_knn: int = 16
    pixel_chunk: int = 1 << 18
    device: str = "auto"

    def __post_init__(self) -> None:
        require(self.mode in FUSION_MODES, ConfigError, f"fusion mode must be one of {FUSION_MODES}, got {self.mode!r}")
        require(
            1 <= self.mu_min <= self.mu_max,
            ConfigError,
            f"fusion mu range must satisfy 1 <= mu_min <= mu_max, got mu_min={self.mu_min}, mu_max={self.mu_max}",
        )
        for name in ("eps_per_mu", "eta_per_mu", "tau_scale", "fixed_reproj_px", "fixed_rel_depth"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, ConfigError, f"fusion {name} must be > 0, got {value}")
        for name in ("tau0", "d2hc_prob", "fixed_prob"):
            value = getattr(self, name)
            require(0.0 <= value < 1.0, ConfigError, f"fusion {name} must be in [0, 1), got {value}")
        require(
            self.fixed_min_views >= 1, ConfigError, f"fusion fixed_min_views must be >= 1, got {self.fixed_min_views}"
        )
        require(self.num_src >= 1, ConfigError, f"fusion num_src must be >= 1, got {self.num_src}")
        require(
            self.voxel_size is None or (math.isfinite(self.voxel_size) and self.voxel_size > 0),
            ConfigError,
            f"fusion voxel_size must be > 0 or None, got {self.voxel_size}",
        )
        require(self.normals_knn >= 3, ConfigError, f"fusion normals_knn must be >= 3, got {self.normals_knn}")
        require(self.pixel_chunk >= 1, ConfigError, f"fusion pixel_chunk must be >= 1, got {self.pixel_chunk}")

    def levels(self) -> list[int]:
        """The consistency levels ``mu`` of the dynamic modes, ``mu_min .. mu_max``."""
        return list(range(self.mu_min, self.mu_max + 1))


def epsilon(mu: int, params: FusionParams) -> float:
    """Reprojection-error threshold in pixels at level ``mu``: ``mu * eps_per_mu`` (paper: ``mu / 4``)."""
    return mu * params.eps_per_mu


def eta(mu: int, params: FusionParams) -> float:
    """Relative depth-error threshold at level ``mu``: ``mu * eta_per_mu`` (paper: ``mu / 1300``)."""
    return mu * params.eta_per_mu


def tau(mu: int, params: FusionParams) -> float:
    """Dynamic probability threshold at level ``mu``: ``tau0 * exp((mu - mu_max) / tau_scale)``.

    With the paper's values ``tau(2) = 0.6 * exp(-1) ~ 0.2207`` and ``tau(10) = 0.6``.
    """
    return params.tau0 * math.exp((mu - params.mu_max) / params.tau_scale)


def select_pixels(
    psi: torch.Tensor, phi: torch.Tensor, confidence: torch.Tensor, params: FusionParams
) -> tuple[torch.Tensor, torch.Tensor]:
    """Decide which reference pixels are kept and which source views their fused depth averages.

    Args:
        psi: (N, S) reprojection error in pixels of N reference pixels against S source views;
            ``inf`` where the check is impossible (outside the source, invalid source depth).
        phi: (N, S) relative depth error ``|d_reproj - d_ref| / d_ref``; ``inf`` where impossible.
        confidence: (N,) confidence (probability of the selected depth) of the reference pixels.
        params: the fusion settings (mode and thresholds).

    Returns:
        keep: (N,) bool, the pixel is reliable.
        used: (N, S) bool, the source views whose depths are averaged into the pixel (all False where
        ``keep`` is False).
    """
    sizes = check_shapes([(psi, "N S", "psi"), (phi, "N S", "phi"), (confidence, "N", "confidence")])
    n, s = sizes["N"], sizes["S"]
    if params.mode == "fixed":
        used = (psi < params.fixed_reproj_px) & (phi < params.fixed_rel_depth)
        keep = (used.sum(dim=1) >= params.fixed_min_views) & (confidence > params.fixed_prob)
        return keep, used & keep.unsqueeze(1)

    keep = torch.zeros(n, dtype=torch.bool, device=psi.device)
    used = torch.zeros(n, s, dtype=torch.bool, device=psi.device)
    # Ascending levels: a later (larger) passing level overwrites the views of a smaller one, so `used`
    # ends with the consistent set of the largest level at which the pixel passes.
    for mu in params.levels():
        consistent = (psi < epsilon(mu, params)) & (phi < eta(mu, params))
        threshold = tau(mu, params) if params.mode == "nr2" else params.d2hc_prob
        passes = (consistent.sum(dim=1) >= mu) & (confidence > threshold)
        used = torch.where(passes.unsqueeze(1), consistent, used)
        keep |= passes
    return keep, used
