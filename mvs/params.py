"""The parameters of one reconstruction, declared once.

Every parameter a job, ``nr2 reconstruct`` or the engine takes is a :class:`Param` below: its default,
its meaning, the range the engine accepts and, where the service is stricter (a job must stay within
what a worker can afford), the service's range. Everything else is derived from these:

- :class:`ReconstructParams` (here), the engine's parameters of a scene (:func:`mvs.pipeline.reconstruct`);
- :class:`mvs.inference.InferenceOptions`, the test-time settings of the network (same :class:`Param`\\ s);
- ``api_schemas.jobs.JobParams``, the HTTP API's model: its pydantic fields are made from :data:`JOB_PARAMS`
  and the module checks at import that the model has exactly those fields;
- the options of ``nr2 reconstruct`` (``nr2_cli.commands.reconstruct``) and ``docs/parameters.md``
  (:func:`markdown_table`, kept equal by ``tests/test_params.py``).

This module imports only the standard library and :mod:`mvs.errors` (no torch, no numpy): the API and the
client import it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal, get_args

from mvs.errors import ConfigError

FusionMode = Literal["nr2", "d2hc", "fixed"]
"""``nr2``: the paper's dynamic fusion, whose confidence threshold depends on the number of consistent
views; ``d2hc``: dynamic consistency with D2HC-RMVSNet's fixed confidence threshold; ``fixed``: one fixed
consistency test (the classic MVSNet fusion). The one list of fusion modes of the engine, the API, the
worker, the client and ``metrics.json``."""
FUSION_MODES: tuple[str, ...] = get_args(FusionMode)

Precision = Literal["auto", "fp32", "fp16", "bf16"]
"""Arithmetic of the network: ``auto`` (bf16 where the device runs it natively, fp16 on other CUDA
devices, else fp32), ``fp32``, ``fp16`` (CUDA only), ``bf16``."""
PRECISIONS: tuple[str, ...] = get_args(Precision)

ConfidenceRule = Literal["max", "mass"]
"""``max``: the paper's max probability; ``mass``: probability mass of the winner and its
``confidence_radius`` neighbours on each side (MVSNet)."""
CONFIDENCES: tuple[str, ...] = get_args(ConfidenceRule)

SmoothingRule = Literal["wls", "none"]
"""``wls``: edge-aware confidence-weighted least squares over each depth map (:mod:`mvs.smoothing`); ``none``:
the network's depth as it is (the paper's output)."""
SMOOTHINGS: tuple[str, ...] = get_args(SmoothingRule)

SfmMatcher = Literal["exhaustive", "sequential"]
"""Structure from motion: match every pair of photos, or each photo with its next ones in name order."""
SFM_MATCHERS: tuple[str, ...] = get_args(SfmMatcher)


@dataclass(frozen=True)
class Param:
    """One parameter: its default, its meaning and the values accepted.

    Attributes:
        default: the value when none is given.
        doc: one sentence for the API schema, the CLI help and the docs.
        ge / le: the engine's bounds of a number (None: unbounded).
        choices: the accepted values of a string (None: any).
        service_ge / service_le: the service's bounds where they are tighter than the engine's (a job
            must fit a worker: more planes or pixels cost memory and time); None: the engine's.
        min_length / max_length: bounds of a list of view ids (service only).
    """

    default: Any
    doc: str
    ge: float | None = None
    le: float | None = None
    choices: tuple[str, ...] | None = None
    service_ge: float | None = None
    service_le: float | None = None
    min_length: int | None = None
    max_length: int | None = None

    def field(self, default: Any = dataclasses.MISSING) -> Any:
        """A dataclass field with this default (or ``default``, for a deliberately different one)."""
        value = self.default if default is dataclasses.MISSING else default
        return dataclasses.field(default=value, metadata={"param": self})

    def check(self, name: str, value: Any) -> None:
        """Raise :class:`ConfigError` when ``value`` is outside the engine's range."""
        if value is None:
            return
        if self.choices is not None and value not in self.choices:
            raise ConfigError(f"{name} must be one of {self.choices}, got {value!r}")
        if self.ge is not None and value < self.ge:
            raise ConfigError(f"{name} must be >= {self.ge}, got {value}")
        if self.le is not None and value > self.le:
            raise ConfigError(f"{name} must be <= {self.le}, got {value}")

    @property
    def api_ge(self) -> float | None:
        """The lower bound of a job (the service's, else the engine's)."""
        return self.service_ge if self.service_ge is not None else self.ge

    @property
    def api_le(self) -> float | None:
        """The upper bound of a job (the service's, else the engine's)."""
        return self.service_le if self.service_le is not None else self.le


NUM_DEPTH = Param(256, "Depth planes per reference view.", ge=2, service_ge=8, service_le=1024)
MAX_DIM = Param(640, "Longest image side after downscaling (never upscaled), pixels.", ge=16, service_ge=64,
                service_le=4096)
VIEWS = Param(None, "Ids of the views to reconstruct (at least 2); null for every view of the scene.",
              min_length=2, max_length=10000)
NUM_SRC = Param(4, "Source views per reference view.", ge=1, service_le=10)
FUSION = Param("nr2", "Fusion of the depth maps into one point cloud.", choices=FUSION_MODES)
FIXED_REL_DEPTH = Param(0.01, "fusion=fixed only: largest relative depth difference of a consistent source view.",
                        ge=1e-4, le=0.5)
FIXED_REPROJ_PX = Param(1.0, "fusion=fixed only: largest reprojection error of a consistent source view, pixels.",
                        ge=0.01, le=50.0)
FIXED_MIN_VIEWS = Param(3, "fusion=fixed only: consistent source views a pixel needs to be kept.", ge=1,
                        service_le=10)
FIXED_PROB = Param(0.8, "fusion=fixed only: lowest confidence a pixel needs to be kept.", ge=0.0, le=0.999)
"""The ``fixed`` mode's thresholds; the defaults are MVSNet's (:class:`mvs.fusion.dynamic.FusionParams`). Settings
calibrated on held-out scenes for the shipped weights are in docs/MODEL.md (``scripts/fusion_grid.py``)."""
PRECISION = Param(
    "auto",
    "Arithmetic of the network on the device that runs it (auto: bf16 where the device runs it natively, "
    "fp16 on other CUDA devices, else fp32; fp16 is for CUDA only).",
    choices=PRECISIONS,
)
DEVICE = Param("auto", "Torch device: auto (CUDA when available, else the CPU), cpu, cuda, cuda:N.")
REFINE_RADIUS = Param(8, "Neighbours on each side of the winning plane used by the sub-plane refinement "
                      "(0 disables it).", ge=0)
"""The default 8 was chosen from the measurements in docs/MODEL.md (wider windows refine better; 1 before)."""
CONFIDENCE = Param(
    "mass",
    "Confidence rule: 'max' (the paper's max probability) or 'mass' (probability mass of the winner and its "
    "confidence_radius neighbours, as MVSNet); fusion thresholds apply to it.",
    choices=CONFIDENCES,
)
"""The default ``mass`` was chosen from the measurements in docs/MODEL.md."""
CONFIDENCE_RADIUS = Param(2, "Neighbours on each side counted by 'mass'.", ge=0, service_le=8)
SMOOTHING = Param(
    "wls",
    "Edge-aware smoothing of each depth map: 'wls' (confidence-weighted least squares guided by the reference "
    "image's colour edges: pixels the network is unsure of are filled from confident neighbours) or 'none' "
    "(the network's depth as it is, the paper's output).",
    choices=SMOOTHINGS,
)
"""The default ``wls`` and the settings below were chosen on a tuning set apart from the yardstick
(``scripts/smoothing_grid.py``, docs/MODEL.md)."""
SMOOTHING_LAMBDA = Param(0.5, "Smoothing: weight of the smoothness against the network's depth.", ge=0.0,
                         service_le=1000.0)
SMOOTHING_SIGMA = Param(24.0, "Smoothing: colour difference (0-255 levels over RGB) at which a neighbour counts "
                        "exp(-1/2).", ge=0.1, le=1000.0)
SMOOTHING_MIN_CONFIDENCE = Param(0.35, "Smoothing: confidence (probability mass, 'mass' rule) below which a "
                                 "pixel's own depth is ignored.", ge=0.0, le=1.0)
SMOOTHING_KEEP_CONFIDENCE = Param(0.7, "Smoothing: confidence from which a pixel keeps the network's depth as "
                                  "it is (above 1: every pixel is smoothed).", ge=0.0, le=2.0)
SFM_MAX_DIM = Param(
    1600, "Photos without cameras: longest side for structure from motion (features, undistorted images).",
    ge=64, service_le=8192,
)
SFM_MATCHER = Param(
    "exhaustive",
    "Photos without cameras: match every pair (exhaustive) or each photo with its next ones "
    "in name order (sequential, for walks and videos).",
    choices=SFM_MATCHERS,
)
SFM_REFINE_PRINCIPAL_POINT = Param(
    False, "Photos without cameras: let bundle adjustment move the principal point off centre."
)

JOB_PARAMS: dict[str, Param] = {
    "num_depth": NUM_DEPTH,
    "max_dim": MAX_DIM,
    "views": VIEWS,
    "num_src": NUM_SRC,
    "fusion": FUSION,
    "fixed_rel_depth": FIXED_REL_DEPTH,
    "fixed_reproj_px": FIXED_REPROJ_PX,
    "fixed_min_views": FIXED_MIN_VIEWS,
    "fixed_prob": FIXED_PROB,
    "precision": PRECISION,
    "sfm_max_dim": SFM_MAX_DIM,
    "sfm_matcher": SFM_MATCHER,
    "sfm_refine_principal_point": SFM_REFINE_PRINCIPAL_POINT,
    "confidence": CONFIDENCE,
    "confidence_radius": CONFIDENCE_RADIUS,
    "smoothing": SMOOTHING,
    "smoothing_lambda": SMOOTHING_LAMBDA,
    "smoothing_sigma": SMOOTHING_SIGMA,
    "smoothing_min_confidence": SMOOTHING_MIN_CONFIDENCE,
    "smoothing_keep_confidence": SMOOTHING_KEEP_CONFIDENCE,
}
"""What a job may set, in the order of the API's schema. The device is the worker's (not a job's), and the
refinement radius is not offered to jobs; the ``sfm_*`` parameters go to :class:`mvs.sfm.options.SfmOptions`."""

SFM_JOB_PARAMS: dict[str, str] = {
    "sfm_max_dim": "max_dim",
    "sfm_matcher": "matcher",
    "sfm_refine_principal_point": "refine_principal_point",
}
"""Job parameter -> field of :class:`mvs.sfm.options.SfmOptions`."""


def check_params(obj: Any) -> None:
    """Check every :class:`Param` field of a dataclass instance against the engine's range."""
    for f in dataclasses.fields(obj):
        spec = f.metadata.get("param")
        if spec is not None:
            spec.check(f.name, getattr(obj, f.name))


def params_of(cls: type) -> dict[str, Param]:
    """The :class:`Param` of each field of a dataclass declared with :meth:`Param.field`."""
    return {f.name: f.metadata["param"] for f in dataclasses.fields(cls) if "param" in f.metadata}


@dataclass(frozen=True)
class ReconstructParams:
    """The engine's parameters of one reconstruction (frozen: a job's parameters never change once it is
    created). Each field is a :class:`Param` of this module (its ``doc`` says what it means).

    ``views`` None means every view of the scene; every view can serve as a source. ``max_dim`` is the
    resolution policy of :func:`mvs.scene.processed_size`.
    """

    num_depth: int = NUM_DEPTH.field()
    max_dim: int = MAX_DIM.field()
    views: tuple[int, ...] | None = VIEWS.field()
    num_src: int = NUM_SRC.field()
    fusion: str = FUSION.field()
    fixed_rel_depth: float = FIXED_REL_DEPTH.field()
    fixed_reproj_px: float = FIXED_REPROJ_PX.field()
    fixed_min_views: int = FIXED_MIN_VIEWS.field()
    fixed_prob: float = FIXED_PROB.field()
    precision: str = PRECISION.field()
    device: str = DEVICE.field()
    refine_radius: int = REFINE_RADIUS.field()
    confidence: str = CONFIDENCE.field()
    confidence_radius: int = CONFIDENCE_RADIUS.field()
    smoothing: str = SMOOTHING.field()
    smoothing_lambda: float = SMOOTHING_LAMBDA.field()
    smoothing_sigma: float = SMOOTHING_SIGMA.field()
    smoothing_min_confidence: float = SMOOTHING_MIN_CONFIDENCE.field()
    smoothing_keep_confidence: float = SMOOTHING_KEEP_CONFIDENCE.field()

    def __post_init__(self) -> None:
        check_params(self)
        if self.views is not None:
            object.__setattr__(self, "views", tuple(int(v) for v in self.views))

    @classmethod
    def from_job(cls, job: Any, device: str) -> ReconstructParams:
        """The engine's parameters of a job's (validated) parameters, on a worker's device.

        Args:
            job: any object with the attributes named in :data:`JOB_PARAMS` (``api_schemas.jobs.JobParams``).
            device: the worker's device.
        """
        mine = params_of(cls)
        return cls(device=device, **{name: getattr(job, name) for name in JOB_PARAMS if name in mine})


def _accepts(spec: Param, lo: int | None, hi: int | None) -> str:
    if spec.choices is not None:
        return ", ".join(spec.choices)
    if isinstance(spec.default, bool):
        return "true, false"
    if spec.min_length is not None:
        return f"{spec.min_length} to {spec.max_length} distinct ids >= 0, or null"
    if lo is None and hi is None:
        return "any"
    return f"{'' if lo is None else lo}..{'' if hi is None else hi}"


def _json(value: Any) -> str:
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def markdown_table() -> str:
    """The parameters as a Markdown table: the job's (API) range beside the engine's (``docs/parameters.md``)."""
    engine = params_of(ReconstructParams)
    rows = [
        "| parameter | default | a job accepts | the engine accepts | meaning |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, spec in {**JOB_PARAMS, **engine}.items():
        job = _accepts(spec, spec.api_ge, spec.api_le) if name in JOB_PARAMS else "(not a job parameter)"
        eng = _accepts(spec, spec.ge, spec.le) if name in engine else "(SfmOptions)"
        rows.append(f"| `{name}` | `{_json(spec.default)}` | {job} | {eng} | {spec.doc} |")
    return "\n".join(rows) + "\n"


def parameters_doc() -> str:
    """The text of ``docs/parameters.md`` (``NR2_UPDATE_DOCS=1 pytest tests/test_params.py`` rewrites it)."""
    return (
        "# Job parameters\n\n"
        "Generated from `mvs/params.py`, the one definition (`NR2_UPDATE_DOCS=1 pytest tests/test_params.py`\n"
        "rewrites this file; the test fails when it is stale). The HTTP API's `JobParams` (`POST /jobs`,\n"
        "`GET /options`), `nr2 reconstruct`'s options and the engine's `ReconstructParams` take their defaults,\n"
        "ranges and descriptions from it. A job's range is tighter than the engine's where a worker must stay\n"
        "within its memory and time; `device` is the worker's and `refine_radius` the engine's own.\n"
        "`InferenceOptions` (the estimator alone) shares these fields, but defaults `confidence` to `max`,\n"
        "the paper's rule.\n\n" + markdown_table()
    )
