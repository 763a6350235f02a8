"""Montage of a reconstruction: per view, the input image | depth preview | confidence preview.

Usage: python scripts/preview_montage.py SCENE OUT_DIR VIEW,VIEW,... PNG
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from PIL import Image

from mvs.io.images import read_image
from mvs.scene import load_scene


def main() -> None:
    scene_dir, out_dir, views, png = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], Path(sys.argv[4])
    scene = load_scene(scene_dir)
    rows = []
    for v in (int(t) for t in views.split(",")):
        depth = np.asarray(Image.open(out_dir / "previews" / f"{v:08d}_depth.png").convert("RGB"))
        conf = np.asarray(Image.open(out_dir / "previews" / f"{v:08d}_confidence.png").convert("RGB"))
        h, w = depth.shape[:2]
        photo = Image.fromarray(read_image(scene.view(v).image_path))
        image = np.asarray(photo.resize((w, h), Image.Resampling.LANCZOS))
        rows.append(np.concatenate([image, depth, conf], axis=1))
    png.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(png)


if __name__ == "__main__":
    main()
