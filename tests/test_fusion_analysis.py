"""The fusion analyses (scripts/fusion_ceiling.py): the free-space test and the script end to end on a small
generated scene whose "reconstruction" is its own ground truth."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mvs.io.layout import view_files
from mvs.io.pfm import read_pfm, write_pfm
from mvs.scene import load_scene
from mvs.synth import generate_scene

ROOT = Path(__file__).resolve().parents[1]


def _ceiling_module():
    spec = importlib.util.spec_from_file_location("fusion_ceiling", ROOT / "scripts" / "fusion_ceiling.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_free_space_violations_count_sure_sources_that_see_behind_the_point() -> None:
    ceiling = _ceiling_module()
    uv = torch.tensor([[1.0, 1.0], [2.0, 1.0], [3.0, 2.0], [0.0, 0.0]])
    depth = torch.tensor([1.0, 1.0, 1.0, 1.0])
    # One source that is the reference camera itself: the point lands on its own pixel at its own depth.
    src_depth = torch.ones(1, 4, 5)
    src_depth[0, 1, 1] = 1.5  # sees a surface 50 % behind pixel 0's point: a violation
    src_depth[0, 1, 2] = 1.005  # 0.5 % behind: within the margin
    src_depth[0, 2, 3] = 2.0  # far behind, but unsure
    src_conf = torch.full((1, 4, 5), 0.9)
    src_conf[0, 2, 3] = 0.2
    counts = ceiling.free_space_violations(uv, depth, src_depth, src_conf, torch.eye(4).unsqueeze(0))
    assert counts.tolist() == [1, 0, 0, 0]
    # A second, identical source doubles the count; a point behind the camera or outside counts nothing.
    two = ceiling.free_space_violations(uv, depth, src_depth.repeat(2, 1, 1), src_conf.repeat(2, 1, 1),
                                        torch.eye(4).repeat(2, 1, 1))
    assert two.tolist() == [2, 0, 0, 0]
    outside = ceiling.free_space_violations(torch.tensor([[9.0, 1.0]]), torch.tensor([1.0]), src_depth, src_conf,
                                            torch.eye(4).unsqueeze(0))
    assert outside.tolist() == [0]


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_fusion_ceiling_on_exact_depth_keeps_everything_right(tmp_path) -> None:
    scene_dir = tmp_path / "scene"
    generate_scene(scene_dir, seed=3100001, kind="object", views=4, size=(64, 48))
    scene = load_scene(scene_dir)
    rec = tmp_path / "rec"
    for sub in ("depths", "confidence", "cams"):
        (rec / sub).mkdir(parents=True)
    for v in scene.view_ids:
        depth_path, conf_path, cam_path = view_files(rec, v)[:3]
        gt = read_pfm(scene_dir / "gt_depths" / f"{v:08d}.pfm")
        write_pfm(depth_path, gt.astype(np.float32))
        write_pfm(conf_path, np.ones_like(gt, dtype=np.float32))
        shutil.copy(scene_dir / "cams" / f"{v:08d}_cam.txt", cam_path)
    out = tmp_path / "ceiling.txt"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "fusion_ceiling.py"), str(scene_dir), str(rec),
                    "--out", str(out)], check=True, capture_output=True, text=True, cwd=ROOT)
    rows = {}
    for line in out.read_text().splitlines()[2:]:
        name, kept, right, precision, recall, _ = line.rsplit(" | ", 5)
        rows[name] = (int(kept), float(right), float(precision), float(recall))
    # Exact depth: every pixel is right, so the oracles keep them all and score as keeping everything does
    # (the cloud's own precision is not 100 % at 64x48: the ground-truth cloud is sparser than tau there).
    everything = rows["all pixels"]
    assert everything[1] == 100.0
    assert rows["oracle: true error < 0.2 %"] == everything
    one_view = rows["fixed 1 %, 2 px, >= 1 view, conf > 0.5"]
    free = rows["fixed 1 %, 2 px, >= 1 view, conf > 0.5, no free-space violation"]
    # Exact depth is in front of what a source sees only next to silhouettes, where the source's nearest pixel
    # lands on the background (about a tenth of the pixels at 64x48: the test's rounding, not its logic).
    assert 0.85 * one_view[0] <= free[0] < one_view[0]
    assert free[1] == 100.0
    assert any(name.startswith("logistic filter with free-space") for name in rows)
