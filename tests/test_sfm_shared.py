"""Structure from motion on the real photographs of ``../shared/data`` (skipped when it is absent; slow).

fountain-P11 from its images alone against its laser-registered cameras (the goal of issue 13: every view
registered, median rotation error under 0.2 degrees, centre error under 1 % of the scene extent), and
templeSparseRing, whose photos split into two models (the warning must name the dropped photos).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mvs.importers.images import import_images
from mvs.importers.projection_sets import read_projection_set
from mvs.importers.strecha import read_strecha
from mvs.io.cams import read_cam
from mvs.sfm.alignment import pose_errors
from mvs.sfm.options import SfmOptions

pytest.importorskip("pycolmap")

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
FOUNTAIN = DATA / "strecha_fountain-P11"
TEMPLE = DATA / "middlebury_templeSparseRing"


def _errors(summary, scene: Path, truth: dict[str, np.ndarray]):
    sfm = np.stack([read_cam(scene / "cams" / f"{v.id:08d}_cam.txt").cam_T_world for v in summary.views])
    return pose_errors(sfm, np.stack([truth[v.name] for v in summary.views]))


@pytest.mark.slow
@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason="shared data absent")
def test_fountain_from_images_alone_matches_the_laser_registered_cameras(tmp_path: Path) -> None:
    options = SfmOptions(max_dim=1600, refine_principal_point=True)  # median 0.05 deg in the benchmark
    summary, result = import_images(FOUNTAIN / "images", tmp_path / "scene", sfm=options)
    assert len(result.registered) == 11 and result.warnings == []
    errors = _errors(summary, tmp_path / "scene", {im.name: im.cam_T_world for im in read_strecha(FOUNTAIN)})
    assert np.median(errors.rotation_deg) < 0.2, errors.rotation_deg
    assert np.median(errors.centre_relative) < 0.01, errors.centre_relative
    assert errors.centre_relative.max() < 0.01


@pytest.mark.slow
@pytest.mark.skipif(not TEMPLE.is_dir(), reason="shared data absent")
def test_temple_registers_most_views_and_names_the_dropped_ones(tmp_path: Path) -> None:
    summary, result = import_images(TEMPLE, tmp_path / "scene", sfm=SfmOptions(max_dim=None))
    registered = set(result.registered)
    assert len(registered) >= 12
    left_out = [p.name for p in result.photos if p.name not in registered]
    if left_out:
        assert any(all(name in w for name in left_out) for w in result.warnings), result.warnings
    truth = {im.name: im.cam_T_world for im in read_projection_set(TEMPLE / "templeSR_par.txt")}
    errors = _errors(summary, tmp_path / "scene", truth)
    assert np.median(errors.rotation_deg) < 2.0 and np.median(errors.centre_relative) < 0.01
