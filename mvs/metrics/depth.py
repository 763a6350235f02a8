"""Depth errors of a reconstruction's depth maps against the scene's ground-truth depth.

The figures and their definitions are those of :mod:`mvs.metrics.scores` (relative mean absolute error,
shares within 1 %, 2 %, 5 %, coverage; a missing prediction costs a relative error of 1), which
:mod:`mvs.evaluation` uses too, so ``metrics.json`` and ``nr2 evaluate`` report the same numbers for the
same depth maps. The comparison is made at the depth map's resolution, the ground truth resampled to it by
nearest neighbour through the cameras, over the pixels with a valid ground truth (> 0).
"""

from __future__ import annotations

from pathlib import Path

from mvs.io.images import image_size
from mvs.io.layout import depth_camera, view_files
from mvs.io.pfm import read_pfm
from mvs.metrics.scores import DepthScores, depth_scores, resample_gt
from mvs.scene import Scene


def view_depth_scores(scene: Scene, depth_dir: str | Path, view_id: int) -> DepthScores | None:
    """Score the depth map ``depth_dir/depths/{id:08d}.pfm`` against ``gt_depths/{id:08d}.pfm``.

    Args:
        scene: the scene (its ground truth is at the resolution of its images, or any other resolution of the
            same camera).
        depth_dir: the folder holding ``depths/`` (and, optionally, ``cams/`` at the depth maps' resolution).
        view_id: the view.

    Returns:
        The scores, or None when the view has no depth map or no ground-truth depth.
    """
    depth_dir = Path(depth_dir)
    depth_path = view_files(depth_dir, view_id)[0]
    gt_path = scene.gt_depth_path(view_id)
    if gt_path is None or not depth_path.is_file():
        return None
    depth = read_pfm(depth_path)
    gt = read_pfm(gt_path)
    view = scene.view(view_id)
    width, height = view.image_size or image_size(view.image_path)
    gt_cam = view.camera.scaled(gt.shape[1] / width, gt.shape[0] / height)
    pred_cam = depth_camera(scene, depth_dir, view_id, depth.shape)
    return depth_scores(depth, resample_gt(gt, gt_cam, pred_cam, (depth.shape[1], depth.shape[0])))
