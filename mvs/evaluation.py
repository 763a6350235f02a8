"""Depth-map evaluation against ground truth, per scene and overall, for several methods at once.

Figures and the resampling of the ground truth: :mod:`mvs.metrics.scores` (the primitives this harness,
the trainer and ``metrics.json`` share).

Pooling: a scene's figures pool the pixels of all its evaluated views; the overall figures of a method are
the mean over scenes (each scene weighs the same, whatever its size).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mvs.baselines.plane_sweep_ncc import check_ncc_params, ncc_views
from mvs.check import check_shape, require
from mvs.errors import ConfigError, MVSError, SceneError
from mvs.inference import DepthEstimator, InferenceOptions, select_sources
from mvs.io.cams import Camera
from mvs.io.images import image_size
from mvs.io.pfm import read_pfm
from mvs.metrics.scores import FIGURES, THRESHOLDS, DepthScores, depth_scores, resample_gt
from mvs.model.checkpoint import load_model
from mvs.params import DEVICE, MAX_DIM, NUM_DEPTH, NUM_SRC, PRECISION, SMOOTHING
from mvs.scene import CAM_DIR, GT_DEPTH_DIR, IMAGE_DIR, PAIR_FILE, Scene, load_scene, prepare_view

NCC_LABEL = "ncc"


@dataclass(frozen=True)
class DepthPrediction:
    """One view's predicted depth.

    Attributes:
        view_id: the reference view.
        depth: (H, W) float32 metric depth (<= 0 = no prediction).
        camera: the camera at the depth map's resolution (same pose as the scene's).
        seconds: wall time spent on this view.
    """

    view_id: int
    depth: np.ndarray
    camera: Camera
    seconds: float


class Method(Protocol):
    """A depth estimator under evaluation: predictions for the given reference views of a scene."""

    def __call__(self, scene: Scene, view_ids: Sequence[int]) -> Iterable[DepthPrediction]: ...


@dataclass(frozen=True)
class NCCMethod:
    """The plane-sweep NCC baseline (:mod:`mvs.baselines.plane_sweep_ncc`) as an evaluation method."""

    num_depth: int = NUM_DEPTH.default
    max_dim: int = MAX_DIM.default
    num_src: int = NUM_SRC.default
    window: int = 7
    best_k: int = 2
    device: str = DEVICE.default

    def __post_init__(self) -> None:
        check_ncc_params(self.num_depth, self.window, self.best_k, self.num_src)

    def __call__(self, scene: Scene, view_ids: Sequence[int]) -> Iterator[DepthPrediction]:
        for est in ncc_views(
            scene,
            self.num_depth,
            self.max_dim,
            views=view_ids,
            num_src=self.num_src,
            window=self.window,
            best_k=self.best_k,
            device=self.device,
        ):
            yield DepthPrediction(est.view_id, est.depth, est.camera, est.seconds)


class NetworkMethod:
    """A trained NR2-Net checkpoint as an evaluation method (:class:`mvs.inference.DepthEstimator`).

    The checkpoint is loaded when the method is built, so a bad file fails before any scene is processed.
    """

    def __init__(
        self,
        checkpoint: str | os.PathLike | None,
        num_depth: int = NUM_DEPTH.default,
        max_dim: int = MAX_DIM.default,
        num_src: int = NUM_SRC.default,
        device: str = DEVICE.default,
        precision: str = PRECISION.default,
        smoothing: str = SMOOTHING.default,
    ) -> None:
        self.options = InferenceOptions(num_depth=num_depth, num_src=num_src, device=device, precision=precision,
                                        smoothing=smoothing)
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.model, self.meta = load_model(self.checkpoint)
        self.max_dim = max_dim

    def __call__(self, scene: Scene, view_ids: Sequence[int]) -> Iterator[DepthPrediction]:
        estimator = DepthEstimator(self.model, self.options)
        sources = {v: select_sources(scene.view(v).sources, scene.views, self.options.num_src) for v in view_ids}
        uses: dict[int, int] = {}
        for v in view_ids:
            for s in [v, *sources[v]]:
                uses[s] = uses.get(s, 0) + 1
        for v in sorted(uses):
            estimator.add_view(v, *prepare_view(scene, v, self.max_dim))
        for v in view_ids:
            result = estimator.estimate(v, sources[v])
            yield DepthPrediction(v, result.depth, estimator.camera(v), result.seconds)
            for s in [v, *sources[v]]:  # free the features no later view needs
                uses[s] -= 1
                if uses[s] == 0:
                    estimator.release([s])


@dataclass(frozen=True)
class SceneResult:
    """One method on one scene.

    Attributes:
        scene: the scene folder. method: the method's label.
        views: ids of the evaluated views (those with a ground-truth depth map).
        scores: pooled over those views. seconds: total wall time of the method on them.
    """

    scene: Path
    method: str
    views: tuple[int, ...]
    scores: DepthScores
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return {
            **_json_figures(self.scores.figures()),
            "pixels": self.scores.pixels,
            "views": len(self.views),
            "seconds_per_view": round(self.seconds / len(self.views), 4) if self.views else None,
        }


def _json_figures(figures: Mapping[str, float]) -> dict[str, float | None]:
    """Figures with NaN as None (JSON has no NaN)."""
    return {k: (None if math.isnan(v) else round(v, 6)) for k, v in figures.items()}


@dataclass
class EvaluationTable:
    """Results of several methods on several scenes.

    Attributes:
        scenes: the scene folders, in evaluation order. methods: the labels, in order.
        results: one entry per (scene, method).
        settings: parameters worth recording with the figures.
    """

    scenes: list[Path]
    methods: list[str]
    results: list[SceneResult] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)

    def result(self, scene: Path, method: str) -> SceneResult:
        """The result of ``method`` on ``scene``."""
        for r in self.results:
            if r.scene == scene and r.method == method:
                return r
        raise ConfigError(f"no result for method {method!r} on scene {scene}")

    def scene_name(self, scene: Path) -> str:
        """The folder name, or the whole path where two evaluated scenes share a name."""
        names = [s.name for s in self.scenes]
        return scene.name if names.count(scene.name) == 1 else str(scene)

    def overall(self, method: str) -> dict[str, float]:
        """Mean over scenes (with at least one scored pixel) of each figure, plus totals."""
        rows = [r for r in self.results if r.method == method]
        scored = [r for r in rows if r.scores.pixels]
        out = {k: float(np.mean([r.scores.figures()[k] for r in scored])) if scored else math.nan for k in FIGURES}
        views = sum(len(r.views) for r in rows)
        out["scenes"] = len(scored)
        out["views"] = views
        out["pixels"] = sum(r.scores.pixels for r in rows)
        out["seconds_per_view"] = sum(r.seconds for r in rows) / views if views else math.nan
        return out

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary: settings, per-scene figures per method and the overall figures per method."""
        overall = {}
        for m in self.methods:
            o = self.overall(m)
            overall[m] = {
                **_json_figures({k: o[k] for k in FIGURES}),
                "scenes": o["scenes"],
                "views": o["views"],
                "pixels": o["pixels"],
                "seconds_per_view": None if math.isnan(o["seconds_per_view"]) else round(o["seconds_per_view"], 4),
            }
        return {
            "settings": dict(self.settings),
            "methods": list(self.methods),
            "scenes": [
                {
                    "scene": str(s),
                    "name": self.scene_name(s),
                    "methods": {m: self.result(s, m).to_dict() for m in self.methods},
                }
                for s in self.scenes
            ],
            "overall": overall,
        }

    def write_json(self, path: str | os.PathLike) -> None:
        """Write :meth:`to_dict` to ``path`` atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        os.replace(tmp, path)


def _is_scene(path: Path) -> bool:
    return (path / IMAGE_DIR).is_dir() and (path / CAM_DIR).is_dir() and (path / PAIR_FILE).is_file()


def find_scenes(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """Expand each path into scene folders: the path itself if it is a scene, else its sub-folders that are.

    Raises:
        SceneError: a path that does not exist, or is neither a scene nor a folder containing scenes.
    """
    scenes: list[Path] = []
    for raw in paths:
        path = Path(raw)
        require(path.exists(), SceneError, f"{path}: scene folder does not exist")
        require(path.is_dir(), SceneError, f"{path}: expected a scene folder or a folder of scenes, found a file")
        if _is_scene(path):
            found = [path]
        else:
            found = [child for child in sorted(path.iterdir()) if child.is_dir() and _is_scene(child)]
            require(
                bool(found),
                SceneError,
                f"{path}: neither a scene ({IMAGE_DIR}/, {CAM_DIR}/, {PAIR_FILE}) nor a folder of scenes",
            )
        scenes.extend(p for p in found if p not in scenes)
    return scenes


def _views_with_gt(scene: Scene) -> list[int]:
    """The views of a scene that have a ground-truth depth map (raises if there are none)."""
    require(
        scene.gt_depth_dir is not None,
        SceneError,
        f"{scene.root}: no {GT_DEPTH_DIR}/ folder; evaluation needs ground-truth depth maps",
    )
    views = [v for v in scene.view_ids if scene.gt_depth_path(v) is not None]
    require(
        bool(views),
        SceneError,
        f"{scene.root / GT_DEPTH_DIR}: no ground-truth depth map named like a view ({{id:08d}}.pfm); "
        f"views are {scene.view_ids[:10]}",
    )
    return views


def read_gt_depth(scene: Scene, view_id: int) -> tuple[np.ndarray, Camera]:
    """The ground-truth depth of a view, and the scene camera scaled to its resolution."""
    path = scene.gt_depth_path(view_id)
    gt = read_pfm(path)
    require(gt.ndim == 2, SceneError, f"{path}: ground-truth depth must have one channel, got shape {gt.shape}")
    view = scene.view(view_id)
    width, height = view.image_size if view.image_size is not None else image_size(view.image_path)
    return gt, view.camera.scaled(gt.shape[1] / width, gt.shape[0] / height)


@dataclass(frozen=True)
class SweptReference:
    """Reference view 0 of a scene after one sweep of the network (:func:`sweep_reference`).

    Attributes:
        planes: (1, D) plane depths in sweep order.
        image: (H, W, 3) uint8 reference image at the processed resolution.
        gt: (H, W) ground-truth depth resampled to the processed pixels (<= 0 or NaN: none).
    """

    planes: Any
    image: np.ndarray
    gt: np.ndarray


def sweep_reference(
    model: Any, folder: Path, options: InferenceOptions, max_dim: int, consumers: Sequence[Any]
) -> SweptReference:
    """Sweep reference view 0 of a scene with its best sources from ``pair.txt`` once, as ``nr2 evaluate``
    does, feeding every plane's (1, H, W) logits to each consumer's ``update`` (e.g.
    :class:`mvs.inference.OnlineWTA`): the analyses of the decoding (scripts/refine_radius.py,
    scripts/smoothing_grid.py, scripts/confidence_reliability.py) share this."""
    scene = load_scene(folder)
    ref = scene.view_ids[0]
    est = DepthEstimator(model, options)
    sources = select_sources(scene.view(ref).sources, scene.views, options.num_src)
    for v in [ref, *sources]:
        est.add_view(v, *prepare_view(scene, v, max_dim))
    for _, logit in est.stream(ref, sources):
        for consumer in consumers:
            consumer.update(logit)
    gt, gt_cam = read_gt_depth(scene, ref)
    image = est.image(ref)
    h, w = image.shape[:2]
    return SweptReference(est.hypotheses(ref), image, resample_gt(gt, gt_cam, est.camera(ref), (w, h)))


DECODING_COLUMNS = (("abs_rel_capped", "abs rel capped %"), ("within_1", "< 1 %"), ("within_2", "< 2 %"),
                    ("within_5", "< 5 %"), ("within_10", "< 10 %"))
"""Figure -> column header of the decoding analyses' tables (:func:`kind_table`)."""


def kind_table(results: Mapping[str, Mapping[str, Mapping[str, float]]], keys: Sequence[str], label: str) -> list[str]:
    """Markdown rows of the decoding analyses: per kind and overall, one row per variant (means over scenes, %).

    Args:
        results: scene name -> variant key -> figures (:meth:`mvs.metrics.scores.DepthScores.figures`); a
            scene's kind is its name up to the first ``_`` (``nr2 synth``'s ``KIND_SEED`` folders).
        keys: the variants to show, in order. label: the variants' column header.
    """
    groups: dict[str, list[Mapping[str, Mapping[str, float]]]] = {}
    for name, figures in results.items():
        groups.setdefault(name.split("_")[0], []).append(figures)
    groups["all"] = list(results.values())
    lines = [f"| kind | {label} | scenes | " + " | ".join(h for _, h in DECODING_COLUMNS) + " |",
             "|---|---|---|" + "---|" * len(DECODING_COLUMNS)]
    for kind in sorted(groups, key=lambda k: (k == "all", k)):
        for key in keys:
            rows = [f[key] for f in groups[kind]]
            cells = " | ".join(f"{100 * np.mean([row[c] for row in rows]):.2f}" for c, _ in DECODING_COLUMNS)
            lines.append(f"| {kind} | {key} | {len(rows)} | {cells} |")
    return lines


def resumable_scenes(
    paths: Sequence[str | os.PathLike], json_path: Path | None, header: Mapping[str, Any],
    run: Callable[[Path], dict],
) -> dict[str, dict]:
    """``run(folder)`` for every scene under ``paths``, its result kept under the scene's name in
    ``json_path`` (``header`` beside it, the file rewritten after every scene): a scene already in the file
    with the same header is not run again, so a stopped analysis resumes. Returns name -> result."""
    done: dict[str, dict] = {}
    if json_path is not None and json_path.exists():
        saved = json.loads(json_path.read_text())
        if all(saved.get(k) == v for k, v in header.items()):
            done = saved["scenes"]
    for folder in find_scenes(paths):
        if folder.name in done:
            continue
        start = time.perf_counter()
        done[folder.name] = run(folder)
        print(f"{folder.name}: {time.perf_counter() - start:.0f} s", flush=True)
        if json_path is not None:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps({**header, "scenes": done}, indent=1) + "\n")
    return done


def score_prediction(scene: Scene, prediction: DepthPrediction, method: str = "method") -> DepthScores:
    """Score one predicted view against the scene's ground truth (resampled to the prediction's pixels).

    Raises:
        MVSError: the prediction's camera has another pose than the scene's view.
        ShapeError: the depth map is not (H, W).
    """
    view_id = prediction.view_id
    check_shape(prediction.depth, "H W", f"{method}: depth of view {view_id}")
    cam_T_world = scene.camera(view_id).cam_T_world
    require(
        np.allclose(prediction.camera.cam_T_world, cam_T_world, atol=1e-6),
        MVSError,
        f"{method}: view {view_id}: the prediction's camera pose differs from the scene's "
        f"({scene.root / CAM_DIR / f'{view_id:08d}_cam.txt'})",
    )
    gt, gt_cam = read_gt_depth(scene, view_id)
    height, width = prediction.depth.shape
    return depth_scores(prediction.depth, resample_gt(gt, gt_cam, prediction.camera, (width, height)))


def evaluate(
    scenes: Sequence[str | os.PathLike],
    methods: Mapping[str, Method],
    *,
    progress: Callable[[str], None] | None = None,
    settings: Mapping[str, Any] | None = None,
    max_refs: int | None = None,
) -> EvaluationTable:
    """Run every method on every scene and score its depth maps against the ground truth.

    All scenes are loaded and checked before any method runs, so a bad scene fails at once.

    Args:
        scenes: scene folders (each with ``gt_depths/``).
        methods: label -> method; every view that has a ground-truth depth map is evaluated.
        progress: receives one line per view evaluated.
        settings: recorded in the table (e.g. the number of planes).
        max_refs: evaluate only the first ``max_refs`` views with ground truth of each scene (None = all).

    Raises:
        ConfigError: no method or no scene.
        SceneError: a scene that cannot be loaded or has no ground truth.
    """
    require(bool(methods), ConfigError, "evaluate: no method to evaluate")
    require(bool(scenes), ConfigError, "evaluate: no scene to evaluate")
    require(max_refs is None or max_refs >= 1, ConfigError, f"evaluate: max_refs must be >= 1, got {max_refs}")
    loaded = [load_scene(s) for s in scenes]
    wanted = [_views_with_gt(scene)[:max_refs] for scene in loaded]
    table = EvaluationTable([scene.root for scene in loaded], list(methods), settings=dict(settings or {}))
    for scene, view_ids in zip(loaded, wanted, strict=True):
        for label, method in methods.items():
            scores, seconds, seen = DepthScores(), 0.0, []
            predictions = iter(method(scene, view_ids))
            while True:
                started = time.perf_counter()  # the method's own time: image loading and sweeps, not scoring
                prediction = next(predictions, None)
                seconds += time.perf_counter() - started
                if prediction is None:
                    break
                view_scores = score_prediction(scene, prediction, label)
                scores = scores + view_scores
                seen.append(prediction.view_id)
                if progress is not None:
                    progress(
                        f"{scene.root.name}: {label} view {prediction.view_id}: abs_rel {view_scores.abs_rel:.4f} "
                        f"({prediction.seconds:.2f} s)"
                    )
            require(
                sorted(seen) == sorted(view_ids),
                MVSError,
                f"{label}: on {scene.root} predicted views {sorted(seen)}, expected {sorted(view_ids)}",
            )
            table.results.append(SceneResult(scene.root, label, tuple(seen), scores, seconds))
    return table


CONFIDENCE_BINS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0001)
"""Edges of the confidence bins of :func:`reliability`."""


@dataclass
class ReliabilityTable:
    """Per confidence bin: pixels and how many are within each of :data:`THRESHOLDS` (sums; they add up).

    Attributes:
        edges: (B + 1,) bin edges. pixels: (B,) pixels with ground truth per bin.
        within: (B, T) pixels per bin with a relative error below each threshold.
    """

    edges: tuple[float, ...] = CONFIDENCE_BINS
    pixels: np.ndarray = field(default_factory=lambda: np.zeros(len(CONFIDENCE_BINS) - 1, dtype=np.int64))
    within: np.ndarray = field(default_factory=lambda: np.zeros((len(CONFIDENCE_BINS) - 1, len(THRESHOLDS)),
                                                                dtype=np.int64))

    def add(self, confidence: np.ndarray, depth: np.ndarray, gt: np.ndarray) -> None:
        """Count one view: (H, W) confidence, predicted depth and ground truth (<= 0 = unknown)."""
        check_shape(confidence, "H W", "confidence")
        check_shape(depth, "H W", "depth", {"H": confidence.shape[0], "W": confidence.shape[1]})
        check_shape(gt, "H W", "gt", {"H": confidence.shape[0], "W": confidence.shape[1]})
        valid = np.isfinite(gt) & (gt > 0)
        pred, ref = depth[valid].astype(np.float64), gt[valid].astype(np.float64)
        rel = np.where(np.isfinite(pred) & (pred > 0), np.abs(pred - ref) / ref, 1.0)
        b = np.clip(np.digitize(confidence[valid], self.edges) - 1, 0, len(self.edges) - 2)
        self.pixels += np.bincount(b, minlength=len(self.pixels))
        for t, threshold in enumerate(THRESHOLDS):
            self.within[:, t] += np.bincount(b, weights=rel < threshold, minlength=len(self.pixels)).astype(np.int64)

    def shares(self, threshold: float = 0.01) -> np.ndarray:
        """(B,) share of each bin's pixels within ``threshold`` (NaN for an empty bin)."""
        require(threshold in THRESHOLDS, ConfigError, f"threshold must be one of {THRESHOLDS}, got {threshold}")
        t = THRESHOLDS.index(threshold)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.pixels > 0, self.within[:, t] / np.maximum(self.pixels, 1), np.nan)

    def is_monotonic(self, threshold: float = 0.01, min_pixels: int = 100) -> bool:
        """Whether the share within ``threshold`` rises with the confidence over bins of >= ``min_pixels``."""
        shares = self.shares(threshold)[self.pixels >= min_pixels]
        return bool(np.all(np.diff(shares) >= 0))
