"""Colourised depth and confidence previews."""

from __future__ import annotations

import numpy as np
from PIL import Image

from mvs.previews import apply_ramp, colorize_confidence, colorize_depth, write_view_previews


def test_ramp_clips_and_paints_invalid_black():
    rgb = apply_ramp(np.array([[0.0, 1.0, np.nan, 2.0]]))
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 4, 3)
    assert rgb[0, 2].tolist() == [0, 0, 0]
    assert rgb[0, 3].tolist() == rgb[0, 1].tolist()  # clipped to the end of the ramp
    assert rgb[0, 0].tolist() != rgb[0, 1].tolist()


def test_depth_preview_orders_near_and_far_and_blacks_out_holes():
    depth = np.array([[2.0, 4.0, 8.0, 0.0]])
    rgb = colorize_depth(depth, 2.0, 8.0)
    assert rgb[0, 3].tolist() == [0, 0, 0]
    assert rgb[0, 0].tolist() == apply_ramp(np.array([[0.0]]))[0, 0].tolist()  # near = start of the ramp
    assert rgb[0, 2].tolist() == apply_ramp(np.array([[1.0]]))[0, 0].tolist()  # far = end
    assert colorize_depth(np.zeros((3, 3))).max() == 0


def test_write_view_previews(tmp_path):
    depth = np.linspace(1, 5, 12 * 16, dtype=np.float32).reshape(12, 16)
    conf = np.linspace(0, 1, 12 * 16, dtype=np.float32).reshape(12, 16)
    dpath, cpath = write_view_previews(tmp_path, 7, depth, conf, (1.0, 5.0))
    assert dpath == tmp_path / "previews" / "00000007_depth.png"
    assert cpath == tmp_path / "previews" / "00000007_confidence.png"
    for path in (dpath, cpath):
        with Image.open(path) as im:
            assert im.size == (16, 12) and im.mode == "RGB"
    assert np.array_equal(np.asarray(Image.open(cpath)), colorize_confidence(conf))
