"""NR2-Net: feature extractor, view-weighted cost maps, non-local recurrent U-Net, depth attention."""

from mvs.model.config import NR2Config
from mvs.model.nr2net import NR2Net, build_model

__all__ = ["NR2Config", "NR2Net", "build_model"]
