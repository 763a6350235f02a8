"""Classical depth estimators that the network is measured against."""

from mvs.baselines.plane_sweep_ncc import NCCView, ncc_depth, ncc_reconstruct, ncc_view, ncc_views

__all__ = ["NCCView", "ncc_depth", "ncc_reconstruct", "ncc_view", "ncc_views"]
