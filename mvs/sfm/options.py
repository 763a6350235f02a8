"""Settings of one structure-from-motion run."""

from __future__ import annotations

from dataclasses import dataclass

from mvs.errors import ConfigError
from mvs.params import SFM_MATCHER, SFM_MATCHERS, SFM_MAX_DIM, SFM_REFINE_PRINCIPAL_POINT, SfmMatcher

CAMERA_MODELS: tuple[str, ...] = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE")
"""COLMAP camera models offered (the mapper refines them; undistortion then makes a pinhole)."""
CAMERA_MODES: tuple[str, ...] = ("auto", "single", "per-image")


@dataclass(frozen=True)
class SfmOptions:
    """How to run structure from motion.

    Attributes:
        max_dim: longest image side (pixels) for feature extraction and for the undistorted images
            (None: full size).
        matcher: ``exhaustive`` (every pair: best for unordered photos, grows with the square of the
            count) or ``sequential`` (each photo with the next ``overlap`` in name order, for videos and walks).
        overlap: photos ahead that sequential matching pairs each photo with.
        camera_model: the COLMAP model the mapper refines.
        camera_mode: ``single`` (one camera shared by every photo), ``per-image``, or ``auto``:
            single when every photo has the same size and the same EXIF focal length (or none).
        refine_principal_point: let bundle adjustment move the principal point off the image centre
            (right for well-spread photos of one camera; with few or similar viewpoints it is poorly
            determined, so it is off by default).
        max_features: SIFT features kept per image.
        min_registered: fewest registered photos for a usable result.
        num_threads: CPU threads (-1: every core).
        seed: random seed of the mapper (fixed for repeatable runs).
    """

    max_dim: int | None = SFM_MAX_DIM.default
    matcher: SfmMatcher = SFM_MATCHER.default
    overlap: int = 10
    camera_model: str = "SIMPLE_RADIAL"
    camera_mode: str = "auto"
    refine_principal_point: bool = SFM_REFINE_PRINCIPAL_POINT.default
    max_features: int = 8192
    min_registered: int = 3
    num_threads: int = -1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_dim is not None and self.max_dim < 64:
            raise ConfigError(f"SfM max_dim must be >= 64 pixels, got {self.max_dim}")
        if self.matcher not in SFM_MATCHERS:
            raise ConfigError(f"matcher must be one of {', '.join(SFM_MATCHERS)}, got {self.matcher!r}")
        if self.camera_model not in CAMERA_MODELS:
            raise ConfigError(f"camera model must be one of {', '.join(CAMERA_MODELS)}, got {self.camera_model!r}")
        if self.camera_mode not in CAMERA_MODES:
            raise ConfigError(f"camera mode must be one of {', '.join(CAMERA_MODES)}, got {self.camera_mode!r}")
        if self.overlap < 1 or self.max_features < 100 or self.min_registered < 2:
            raise ConfigError(
                f"need overlap >= 1, max_features >= 100, min_registered >= 2; got {self.overlap}, "
                f"{self.max_features}, {self.min_registered}"
            )
