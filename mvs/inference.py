"""Test-time depth estimation with NR2-Net, streaming over depth planes.

The probability volume is never stored: :class:`OnlineWTA` keeps, per pixel, the running maximum
logit, its plane index, a running log-sum-exp and the logits of the planes next to the current
winner (for a probability-weighted sub-plane refinement). Peak memory therefore does not grow with
the number of planes D. Image features are computed once per view and reused for every reference view.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mvs import params
from mvs.check import check_shape
from mvs.device import resolve_device
from mvs.errors import ConfigError
from mvs.geometry import inverse_depth_hypotheses, relative_projection
from mvs.io.cams import Camera
from mvs.model.config import SWEEPS
from mvs.model.fast_sweep import FastSweep, Sections
from mvs.model.features import standardize_images
from mvs.model.nr2net import NR2Net
from mvs.model.precision import autocast, resolve_precision
from mvs.smoothing import SmoothingOptions, smooth_index

ENGINES = ("fast", "reference")


class OnlineWTA:
    """Winner-take-all over a stream of per-plane logits, in constant memory.

    Feed planes in order with :meth:`update`; :meth:`result` gives the winning plane, the max
    probability ``exp(max - logsumexp)``, the log-sum-exp and a refined fractional plane index: the
    probability-weighted mean index over the winner and its ``radius`` neighbours on each side.
    With ``mass_radius`` set, :meth:`mass` gives the probability mass of the winner and its
    ``mass_radius`` neighbours on each side (MVSNet's confidence), from the same single pass.
    """

    def __init__(self, radius: int = 1, mass_radius: int | None = None) -> None:
        if radius < 0:
            raise ConfigError(f"refinement radius must be >= 0, got {radius}")
        if mass_radius is not None and mass_radius < 0:
            raise ConfigError(f"confidence mass radius must be >= 0, got {mass_radius}")
        self.radius = radius
        self.mass_radius = mass_radius
        self._r = max(radius, mass_radius or 0)  # radius of the kept window of logits
        self.count = 0
        self.max: torch.Tensor | None = None
        self.index: torch.Tensor | None = None
        self.lse: torch.Tensor | None = None
        self.window: torch.Tensor | None = None  # (B, 2R+1, H, W) logits around the winner
        self.history: list[torch.Tensor] = []  # the last R logits

    @classmethod
    def over(cls, logits: torch.Tensor, radius: int = 1, mass_radius: int | None = None) -> OnlineWTA:
        """The winner-take-all fed with a whole volume of logits at once.

        Args:
            logits: (B, D, H, W) logits in sweep order (any float dtype; fed as float32).
        """
        check_shape(logits, "B D H W", "logits")
        wta = cls(radius, mass_radius)
        for logit in logits.float().unbind(1):
            wta.update(logit)
        return wta

    def update(self, logit: torch.Tensor) -> None:
        """Consume the next plane's logits, (B, H, W)."""
        check_shape(logit, "B H W", "logit")
        logit = logit.float()
        k = self.count
        r = self._r
        if self.max is None:
            self.max = logit.clone()
            self.index = torch.zeros_like(logit, dtype=torch.long)
            self.lse = logit.clone()
            self.window = torch.full((*logit.shape[:1], 2 * r + 1, *logit.shape[1:]), -torch.inf)
            self.window = self.window.to(logit.device)
            self.window[:, r] = logit
        else:
            better = logit > self.max
            self.lse = torch.logaddexp(self.lse, logit)
            self.max = torch.where(better, logit, self.max)
            self.index = torch.where(better, torch.full_like(self.index, k), self.index)
            if r:
                # Right neighbours of a winner that stays: plane k is neighbour k - index, in one scatter.
                offset = k - self.index
                right = ((offset >= 1) & (offset <= r) & ~better).unsqueeze(1)
                slot = (r + offset).clamp(max=2 * r).unsqueeze(1)
                self.window.scatter_(1, slot, torch.where(right, logit.unsqueeze(1), self.window.gather(1, slot)))
                # A new winner: the last r planes on its left, itself, nothing yet on its right.
                left = self.history[-r:]
                none = torch.full_like(logit, -torch.inf)
                fresh = torch.stack([none] * (r - len(left)) + left + [logit] + [none] * r, dim=1)
                self.window = torch.where(better.unsqueeze(1), fresh, self.window)
        if r:
            self.history.append(logit)
            if len(self.history) > r:
                self.history.pop(0)
        self.count += 1

    def _window_prob(self, radius: int) -> torch.Tensor:
        """(B, 2 radius + 1, H, W) probabilities of the winner's neighbours (0 where absent)."""
        R = self._r
        return torch.exp(self.window[:, R - radius : R + radius + 1] - self.lse.unsqueeze(1))

    def result(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(index (B,H,W) long, max probability (B,H,W), log-sum-exp (B,H,W), refined index (B,H,W) float)."""
        if self.max is None:
            raise ValueError("OnlineWTA.result() before any update()")
        conf = torch.exp(self.max - self.lse)
        return self.index, conf, self.lse, self.refined_index()

    def refined_index(self, radius: int | None = None) -> torch.Tensor:
        """(B, H, W) fractional plane index: the probability-weighted mean over the winner and its ``radius``
        neighbours on each side (None: the refinement radius; any radius up to the kept window's, so one pass
        can compare several)."""
        if self.max is None:
            raise ValueError("OnlineWTA.refined_index() before any update()")
        r = self.radius if radius is None else radius
        if not 0 <= r <= self._r:
            raise ConfigError(f"refinement radius must be in 0..{self._r} (the kept window), got {r}")
        if r == 0:
            return self.index.float()
        prob = self._window_prob(r)  # exp(-inf) = 0 for absent neighbours
        offsets = torch.arange(-r, r + 1, device=prob.device, dtype=prob.dtype).view(1, -1, 1, 1)
        frac = (prob * offsets).sum(1) / prob.sum(1).clamp(min=1e-12)
        return self.index.float() + frac

    def mass(self) -> torch.Tensor:
        """(B, H, W) probability mass of the winner and its ``mass_radius`` neighbours on each side."""
        if self.mass_radius is None:
            raise ValueError("OnlineWTA.mass() needs mass_radius set at construction")
        if self.max is None:
            raise ValueError("OnlineWTA.mass() before any update()")
        return self._window_prob(self.mass_radius).sum(1).clamp(max=1.0)


def sweep_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num_depth: int, sweep: str) -> torch.Tensor:
    """Plane depths in sweep order: uniform in inverse depth, near to far ("forward") or reversed.

    Args:
        depth_min: (B,); depth_max: (B,).

    Returns:
        (B, D) depths.
    """
    if sweep not in SWEEPS:
        raise ConfigError(f"sweep must be one of {SWEEPS}, got {sweep!r}")
    depths = inverse_depth_hypotheses(depth_min, depth_max, num_depth)
    return depths if sweep == "forward" else depths.flip(1)


def index_to_depth(index: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
    """Fractional plane index -> metric depth, interpolating linearly in inverse depth.

    Args:
        index: (B, H, W) fractional index into the planes (sweep order).
        depths: (B, D) plane depths in sweep order, uniform in inverse depth.

    Returns:
        (B, H, W) depth.
    """
    D = depths.shape[1]
    inv_first = (1.0 / depths[:, 0].double()).view(-1, 1, 1)
    inv_last = (1.0 / depths[:, -1].double()).view(-1, 1, 1)
    inv = inv_first + index.double().clamp(0, D - 1) * (inv_last - inv_first) / (D - 1)
    return (1.0 / inv).to(torch.float32)


@dataclass(frozen=True)
class InferenceOptions:
    """Test-time settings. The fields shared with :class:`mvs.params.ReconstructParams` are the same
    :class:`mvs.params.Param` (default, range and meaning there); the others are the estimator's own.

    ``confidence`` defaults to ``"max"`` here, deliberately unlike a reconstruction's ``"mass"``: the
    estimator on its own (``nr2 evaluate``, the tests, the benchmarks) reproduces the paper's rule; a
    reconstruction passes its own rule (:meth:`of`).

    Attributes:
        sweep: "forward" (near to far; the paper at test time), "backward", or None for the model config's.
        engine: "fast" (:class:`mvs.model.fast_sweep.FastSweep`, the default) or "reference"
            (:meth:`NR2Net.sweep`, the training path); the same maths, equal within float rounding.
        channels_last: NHWC memory format in the fast engine (faster on CPUs; same maths).
        compile: ``torch.compile`` the fast engine's warping + cost maps and LSTM updates (needs a C++
            compiler on the CPU; compiling takes minutes per image size on a small CPU; falls back to
            eager execution with a warning when it fails).
    """

    num_depth: int = params.NUM_DEPTH.field()
    num_src: int = params.NUM_SRC.field()
    precision: str = params.PRECISION.field()
    device: str = params.DEVICE.field()
    sweep: str | None = None
    refine_radius: int = params.REFINE_RADIUS.field()
    confidence: str = params.CONFIDENCE.field(default="max")  # the paper's rule: see the docstring
    confidence_radius: int = params.CONFIDENCE_RADIUS.field()
    smoothing: str = params.SMOOTHING.field()
    smoothing_lambda: float = params.SMOOTHING_LAMBDA.field()
    smoothing_sigma: float = params.SMOOTHING_SIGMA.field()
    smoothing_min_confidence: float = params.SMOOTHING_MIN_CONFIDENCE.field()
    smoothing_keep_confidence: float = params.SMOOTHING_KEEP_CONFIDENCE.field()
    engine: str = "fast"
    channels_last: bool = True
    compile: bool = False

    def __post_init__(self) -> None:
        params.check_params(self)
        if self.sweep is not None and self.sweep not in SWEEPS:
            raise ConfigError(f"sweep must be one of {SWEEPS}, got {self.sweep!r}")
        if self.engine not in ENGINES:
            raise ConfigError(f"engine must be one of {ENGINES}, got {self.engine!r}")

    def smoothing_options(self) -> SmoothingOptions:
        """The settings of :func:`mvs.smoothing.smooth_index` of these options."""
        return SmoothingOptions(lam=self.smoothing_lambda, sigma=self.smoothing_sigma,
                                min_confidence=self.smoothing_min_confidence,
                                keep_confidence=self.smoothing_keep_confidence)

    @classmethod
    def of(cls, reconstruct: params.ReconstructParams, **overrides: object) -> InferenceOptions:
        """The options of a reconstruction: every field the two share, taken from ``reconstruct``."""
        shared = params.params_of(cls).keys() & params.params_of(type(reconstruct)).keys()
        return cls(**{name: getattr(reconstruct, name) for name in sorted(shared)}, **overrides)


@dataclass
class DepthResult:
    """One view's output.

    Attributes:
        depth: (H, W) float32 metric depth. confidence: (H, W) float32 max probability, or the
            probability mass around the winner with ``InferenceOptions.confidence="mass"``.
        seconds: wall time of the view (excluding the shared feature extraction of other views).
    """

    depth: np.ndarray
    confidence: np.ndarray
    seconds: float


class DepthEstimator:
    """Depth and confidence per reference view with a loaded network.

    Features of each view are computed once (on first use) and cached for every later reference view.
    """

    def __init__(self, model: NR2Net, options: InferenceOptions | None = None) -> None:
        self.options = options or InferenceOptions()
        self.device = resolve_device(self.options.device)
        self.precision = resolve_precision(self.options.precision, self.device)
        self.model = model.to(self.device).eval()
        self.sweep = self.options.sweep if self.options.sweep is not None else model.cfg.sweep
        fast = self.options.engine == "fast"
        self._fast = FastSweep(self.model, self.options.channels_last, compile=self.options.compile) if fast else None
        self._images: dict[int, np.ndarray] = {}
        self._cameras: dict[int, Camera] = {}
        self._features: dict[int, torch.Tensor] = {}

    def add_view(self, view_id: int, image: np.ndarray, camera: Camera) -> None:
        """Register a processed view: image (H, W, 3) uint8 with H, W divisible by 4, and its camera."""
        check_shape(image, "H W 3", f"image of view {view_id}")
        self._images[view_id] = image
        self._cameras[view_id] = camera
        self._features.pop(view_id, None)

    def image(self, view_id: int) -> np.ndarray:
        """(H, W, 3) uint8 image of a registered view (at the processed resolution)."""
        return self._images[view_id]

    def camera(self, view_id: int) -> Camera:
        """The camera of a registered view (at the processed resolution)."""
        return self._cameras[view_id]

    def features(self, view_id: int) -> torch.Tensor:
        """(1, C, H, W) cached features of a registered view."""
        if view_id not in self._features:
            pixels = torch.from_numpy(np.array(self._images[view_id], copy=True))
            img = pixels.permute(2, 0, 1).unsqueeze(0).to(self.device)
            with torch.inference_mode(), autocast(self.device, self.precision):
                feat = self.model.extract_features(standardize_images(img))
            self._features[view_id] = feat
        return self._features[view_id]

    def release(self, view_ids: Sequence[int]) -> None:
        """Drop cached features of views no longer needed."""
        for v in view_ids:
            self._features.pop(v, None)

    def stream(
        self, ref_id: int, src_ids: Sequence[int], engine: str | None = None
    ) -> Iterator[tuple[int, torch.Tensor]]:
        """The raw per-plane logits (k, (1, H, W)) of a reference view, for tests and analysis.

        ``engine``: "fast" or "reference" (None: the options' engine); the two agree within float rounding.
        Sources of different sizes go through the reference engine (the fast one sweeps them as one batch).
        """
        engine = engine or self.options.engine
        if engine not in ENGINES:
            raise ConfigError(f"engine must be one of {ENGINES}, got {engine!r}")
        if engine == "fast" and len({self._images[s].shape for s in src_ids}) == 1:
            yield from self._fast_logits([ref_id], [list(src_ids)], None)
            return
        ref = self._cameras[ref_id]
        transforms = [
            torch.from_numpy(relative_projection(self._cameras[s], ref)).float().unsqueeze(0).to(self.device)
            for s in src_ids
        ]
        depths = self.hypotheses(ref_id)
        with torch.inference_mode(), autocast(self.device, self.precision):
            ref_feat = self.features(ref_id)
            srcs = [self.features(s) for s in src_ids]
            yield from self.model.sweep(ref_feat, srcs, transforms, depths)

    def hypotheses(self, ref_id: int) -> torch.Tensor:
        """(1, D) plane depths of a reference view in sweep order."""
        cam = self._cameras[ref_id]
        dmin = torch.tensor([cam.depth_min], dtype=torch.float32, device=self.device)
        dmax = torch.tensor([cam.depth_max], dtype=torch.float32, device=self.device)
        return sweep_hypotheses(dmin, dmax, self.options.num_depth, self.sweep)

    def estimate(self, ref_id: int, src_ids: Sequence[int]) -> DepthResult:
        """Depth and confidence of one reference view from the given source views."""
        return self.estimate_many([ref_id], [src_ids])[0]

    def estimate_many(
        self, ref_ids: Sequence[int], src_ids: Sequence[Sequence[int]], sections: Sections | None = None
    ) -> list[DepthResult]:
        """Depth and confidence of several reference views, swept together as one batch.

        With the fast engine the references go through one sweep when they have the same size and the
        same number of sources (else one after the other); the result of each is the one
        :meth:`estimate` gives it alone, within float rounding. ``seconds`` of each is the batch's wall
        time divided by its size. ``sections`` is a profiling hook (see :data:`mvs.model.fast_sweep.Sections`).
        """
        if len(ref_ids) != len(src_ids):
            raise ConfigError(f"{len(ref_ids)} reference views but {len(src_ids)} source lists")
        lists = []
        for ref_id, srcs in zip(ref_ids, src_ids, strict=True):
            if not srcs:
                raise ConfigError(f"view {ref_id}: at least one source view is needed")
            lists.append(list(srcs)[: self.options.num_src])
        if not ref_ids:
            return []
        # One batch needs one reference size, one number of sources and one source size.
        layout = {(self._images[r].shape, len(srcs)) for r, srcs in zip(ref_ids, lists, strict=True)}
        src_shapes = {self._images[v].shape for srcs in lists for v in srcs}
        if self._fast is None or len(layout) > 1 or len(src_shapes) > 1:
            if self._fast is not None and len(src_shapes) == 1:
                return [self.estimate_many([r], [s], sections)[0] for r, s in zip(ref_ids, lists, strict=True)]
            return [self._estimate_reference(r, s) for r, s in zip(ref_ids, lists, strict=True)]
        return self._estimate_fast(list(ref_ids), lists, sections)

    def _wta(self) -> OnlineWTA:
        mass = self.options.confidence == "mass" or self.options.smoothing == "wls"
        return OnlineWTA(self.options.refine_radius, self.options.confidence_radius if mass else None)

    def _finish(
        self, wta: OnlineWTA, depths: torch.Tensor, ref_ids: Sequence[int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(depth (B, H, W), confidence (B, H, W)) from a fed winner-take-all, the (B, D) planes and the B
        reference views (whose images guide the smoothing)."""
        _, conf, _, refined = wta.result()
        mass = wta.mass() if wta.mass_radius is not None else None
        if self.options.smoothing == "wls":
            images = torch.from_numpy(np.stack([self._images[r] for r in ref_ids])).to(self.device)
            refined = smooth_index(refined, mass, images, self.options.smoothing_options())
        if self.options.confidence == "mass":
            conf = mass
        depth = index_to_depth(refined, depths)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return depth, conf

    def _estimate_reference(self, ref_id: int, src_ids: list[int]) -> DepthResult:
        start = time.perf_counter()
        wta = self._wta()
        for _, logit in self.stream(ref_id, src_ids, engine="reference"):
            wta.update(logit)
        depth, conf = self._finish(wta, self.hypotheses(ref_id), [ref_id])
        return DepthResult(
            depth=depth[0].cpu().numpy().astype(np.float32),
            confidence=conf[0].float().cpu().numpy().astype(np.float32),
            seconds=time.perf_counter() - start,
        )

    def _estimate_fast(
        self, ref_ids: list[int], src_ids: list[list[int]], sections: Sections | None
    ) -> list[DepthResult]:
        start = time.perf_counter()
        wta = self._wta()
        for _, logit in self._fast_logits(ref_ids, src_ids, sections):
            wta.update(logit)
        with torch.inference_mode():
            depth, conf = self._finish(wta, torch.cat([self.hypotheses(r) for r in ref_ids]), ref_ids)
        seconds = (time.perf_counter() - start) / len(ref_ids)
        depth = depth.cpu().numpy().astype(np.float32)
        conf = conf.float().cpu().numpy().astype(np.float32)
        return [DepthResult(depth=depth[b], confidence=conf[b], seconds=seconds) for b in range(len(ref_ids))]

    def _fast_logits(
        self, ref_ids: list[int], src_ids: list[list[int]], sections: Sections | None
    ) -> Iterator[tuple[int, torch.Tensor]]:
        """(k, (B, H, W)) logits of plane k of B references swept together by the fast engine."""
        if self._fast is None:
            raise ConfigError("the fast engine is off (InferenceOptions.engine='reference')")
        depths = torch.cat([self.hypotheses(r) for r in ref_ids])  # (B, D)
        transforms = torch.stack([
            torch.stack([torch.from_numpy(relative_projection(self._cameras[s], self._cameras[r])).float()
                         for s in srcs])
            for r, srcs in zip(ref_ids, src_ids, strict=True)
        ]).to(self.device)  # (B, N, 4, 4)
        kwargs = {} if sections is None else {"sections": sections}
        with torch.inference_mode(), autocast(self.device, self.precision):
            ref_feat = torch.cat([self.features(r) for r in ref_ids])
            src_feat = torch.stack([torch.cat([self.features(s) for s in srcs]) for srcs in src_ids])
            yield from self._fast.sweep(ref_feat, src_feat, transforms, depths, **kwargs)


def select_sources(sources: Sequence[tuple[int, float]], available: Mapping[int, object], num_src: int) -> list[int]:
    """The best ``num_src`` source ids of a pair list that are available."""
    return [s for s, _ in sources if s in available][:num_src]
