"""Synthetic multi-view scenes with exact ground truth, for training and testing NR2-Net.

Three kinds of worlds (``object`` turntables, ``indoor`` rooms, ``outdoor`` streets) built from
primitive and noise-displaced meshes, textured with solid procedural materials, ray cast with
open3d for exact z-depth, shaded, and passed through a camera sensor model.

- :func:`generate_sample`: one scene in memory (images, cameras, GT depths, pairs) for a trainer.
- :func:`generate_scene`: the same scene written as an MVSNet folder with ``gt_depths/`` and
  ``gt_points.ply``.

Modules: :mod:`~mvs.synth.noise` and :mod:`~mvs.synth.textures` (appearance),
:mod:`~mvs.synth.shapes` (meshes), :mod:`~mvs.synth.layouts` (the kinds of worlds and camera
motion), :mod:`~mvs.synth.cameras`, :mod:`~mvs.synth.render`, :mod:`~mvs.synth.sensor`,
:mod:`~mvs.synth.generate` and :mod:`~mvs.synth.scene_writer`.
"""

from mvs.synth.generate import DEFAULT_SIZE, DEFAULT_VIEWS, KINDS, SynthSample, depth_range, generate_sample
from mvs.synth.scene_writer import generate_scene, write_sample

__all__ = [
    "DEFAULT_SIZE",
    "DEFAULT_VIEWS",
    "KINDS",
    "SynthSample",
    "depth_range",
    "generate_sample",
    "generate_scene",
    "write_sample",
]
