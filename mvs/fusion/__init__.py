"""Depth-map fusion (paper §3.5): consistency checks, the nr2 / d2hc / fixed filters, coloured point clouds."""

from mvs.fusion.dynamic import FUSION_MODES, FusionMode, FusionParams, epsilon, eta, select_pixels, tau
from mvs.fusion.fuse import FusedCloud, ViewFusionStats, fuse_views
from mvs.fusion.scene_fusion import FusionReport, fuse_depth_dir

__all__ = [
    "FUSION_MODES",
    "FusedCloud",
    "FusionMode",
    "FusionParams",
    "FusionReport",
    "ViewFusionStats",
    "epsilon",
    "eta",
    "fuse_depth_dir",
    "fuse_views",
    "select_pixels",
    "tau",
]
