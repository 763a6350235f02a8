"""The output layout of a depth folder: ``depths/``, ``confidence/`` and ``cams/`` per view.

Written by the engine (:mod:`mvs.pipeline`) and the NCC baseline, read by fusion and the metrics.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple


class ViewFiles(NamedTuple):
    """The files of one view: metric depth, confidence (PFM) and the camera used (MVSNet text)."""

    depth: Path
    confidence: Path
    cam: Path


def view_files(depth_dir: str | os.PathLike, view_id: int) -> ViewFiles:
    """``depths/{id:08d}.pfm``, ``confidence/{id:08d}.pfm`` and ``cams/{id:08d}_cam.txt`` under ``depth_dir``."""
    root = Path(depth_dir)
    name = f"{view_id:08d}"
    return ViewFiles(root / "depths" / f"{name}.pfm", root / "confidence" / f"{name}.pfm",
                     root / "cams" / f"{name}_cam.txt")


def view_done(depth_dir: str | os.PathLike, view_id: int) -> bool:
    """True when all three files of the view exist (each is written atomically, so the view is complete)."""
    return all(p.is_file() for p in view_files(depth_dir, view_id))
