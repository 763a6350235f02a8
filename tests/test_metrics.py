"""Point-cloud metrics on clouds with known answers, metrics.json and its schema, and ``nr2 fuse``."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from fusion_scenes import write_ring_scene
from typer.testing import CliRunner

from api_schemas.metrics import SCHEMA_PATH, FusionSettings, ReconstructionMetrics, schema_text
from mvs.errors import ConfigError, SceneError
from mvs.fusion import FusionParams, fuse_depth_dir
from mvs.io.pfm import write_pfm
from mvs.io.ply import read_ply
from mvs.metrics import PointMetricParams, compute_metrics, default_tau, nearest_distances, point_errors
from mvs.scene import load_scene
from nr2_cli.app import build_app
from nr2_cli.errors import EXIT_CONFIG, EXIT_SCENE, classify

RAW = PointMetricParams(tau=0.05, voxel_factor=None)  # cap 0.5


def grid(n: int = 30, spacing: float = 0.1) -> np.ndarray:
    """(n * n, 3) points of a square grid in the plane z = 0."""
    g = np.arange(n) * spacing
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def test_identical_clouds_are_perfect():
    e = point_errors(grid(), grid(), RAW)
    assert (e.accuracy, e.completeness, e.overall) == (0.0, 0.0, 0.0)
    assert (e.precision, e.recall, e.fscore) == (1.0, 1.0, 1.0)
    assert e.reconstruction_points == e.gt_points == 900 and e.cap == pytest.approx(0.5) and e.voxel is None


@pytest.mark.parametrize("shift", [0.01, 0.04])
def test_a_cloud_shifted_along_the_normal_is_off_by_the_shift(shift):
    rec = grid() + [0, 0, shift]  # the nearest point is the one right below (grid spacing 0.1 >> shift)
    e = point_errors(rec, grid(), RAW)
    assert e.accuracy == pytest.approx(shift) and e.completeness == pytest.approx(shift)
    assert e.overall == pytest.approx(shift)
    assert (e.precision, e.recall, e.fscore) == (1.0, 1.0, 1.0)  # shift < tau


def test_a_cloud_shifted_beyond_tau_scores_zero_and_distances_are_capped():
    e = point_errors(grid() + [0, 0, 0.07], grid(), RAW)
    assert e.accuracy == pytest.approx(0.07) and (e.precision, e.recall, e.fscore) == (0.0, 0.0, 0.0)
    e = point_errors(grid() + [0, 0, 3.0], grid(), RAW)
    assert e.accuracy == pytest.approx(0.5) and e.completeness == pytest.approx(0.5)  # capped at 10 tau


def test_half_a_cloud_is_precise_and_half_complete():
    left, right = grid(), grid() + [10.0, 0, 0]  # 10 apart, far beyond the cap
    e = point_errors(left, np.concatenate([left, right]), RAW)
    assert e.accuracy == 0.0 and e.precision == 1.0
    assert e.recall == pytest.approx(0.5) and e.completeness == pytest.approx(0.25)  # half at 0, half at cap 0.5
    assert e.fscore == pytest.approx(2 / 3)
    # ... and the other way round: twice the cloud, half of it an outlier.
    e = point_errors(np.concatenate([left, right]), left, RAW)
    assert e.precision == pytest.approx(0.5) and e.recall == 1.0 and e.accuracy == pytest.approx(0.25)


def test_empty_reconstruction():
    e = point_errors(np.zeros((0, 3)), grid(), RAW)
    assert e.accuracy is None and e.overall is None
    assert e.completeness == pytest.approx(0.5) and (e.precision, e.recall, e.fscore) == (0.0, 0.0, 0.0)


def test_default_tau_is_half_a_percent_of_the_diagonal():
    points = np.array([[0.0, 0, 0], [3.0, 4.0, 12.0]])  # diagonal 13
    assert default_tau(points) == pytest.approx(0.065)
    e = point_errors(grid(), grid())
    assert e.tau == pytest.approx(0.005 * np.hypot(2.9, 2.9)) and e.voxel == pytest.approx(e.tau / 4)


def test_downsampling_keeps_the_answers_of_identical_clouds():
    dense = grid(60, 0.05)
    e = point_errors(dense, dense, PointMetricParams(tau=0.2))  # voxel 0.05: about one point per voxel
    assert e.precision == 1.0 and e.recall == 1.0 and e.accuracy == 0.0


def test_nearest_distances_by_hand():
    d = nearest_distances(np.array([[0.0, 0, 0], [1.0, 1, 0]]), np.array([[0.0, 0, 2.0], [1.0, 1, 0.5]]))
    assert d.tolist() == pytest.approx([np.sqrt(2 + 0.25), 0.5])


def test_metric_errors():
    with pytest.raises(SceneError, match="empty"):
        point_errors(grid(), np.zeros((0, 3)))
    with pytest.raises(ConfigError, match="tau"):
        PointMetricParams(tau=-1.0)
    with pytest.raises(SceneError, match="no extent"):
        point_errors(grid(), np.ones((5, 3)))


# --- metrics.json -----------------------------------------------------------------------------------------


def test_schema_file_is_up_to_date():
    assert SCHEMA_PATH.read_text(encoding="utf-8") == schema_text(), "run: python -m api_schemas.metrics"


def test_fusion_settings_mirror_fusion_params():
    assert set(FusionSettings.model_fields) == {f.name for f in dataclasses.fields(FusionParams)}


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    root = tmp_path_factory.mktemp("ring")
    scene = write_ring_scene(root, views=6, width=80, height=60, num_src=4, gt_spacing=0.05)
    return root, scene


def test_metrics_json_of_fused_ground_truth(ring, tmp_path):
    root, s = ring
    scene = load_scene(root)
    depth_dir = tmp_path / "pred"
    (depth_dir / "depths").mkdir(parents=True)
    for v in range(6):
        noisy = s.depths[v].numpy() * (1.0 + 0.015 * (v % 2))  # odd views 1.5 % too far
        if v == 5:
            continue  # view 5 has no depth map
        write_pfm(depth_dir / "depths" / f"{v:08d}.pfm", noisy)
    report = fuse_depth_dir(scene, depth_dir, tmp_path, FusionParams())
    metrics = compute_metrics(scene, tmp_path, report, depth_dir=depth_dir, view_seconds={0: 1.5}, depth_seconds=9.0)
    on_disk = ReconstructionMetrics.model_validate_json((tmp_path / "metrics.json").read_text())
    assert on_disk == metrics
    assert [v.id for v in metrics.views] == [0, 1, 2, 3, 4]
    assert metrics.views[0].seconds == 1.5 and metrics.views[1].seconds is None
    assert metrics.scene.views == 5 and metrics.scene.missing_views == [5] and metrics.scene.depth_seconds == 9.0
    assert metrics.scene.points == report.points == len(read_ply(tmp_path / "points.ply"))
    assert metrics.fusion is not None and metrics.fusion.mode == "nr2"
    even, odd = metrics.views[0].depth, metrics.views[1].depth
    assert even.abs_rel == 0.0 and even.within_1pct == 1.0 and even.coverage == 1.0
    assert odd.abs_rel == pytest.approx(0.015, rel=1e-4) and odd.within_1pct == 0.0 and odd.within_2pct == 1.0
    assert metrics.depth.abs_rel == pytest.approx(0.015 * 2 / 5, rel=0.05)  # pixel-weighted over 5 views
    assert metrics.views[0].kept_share == pytest.approx(report.views[0].kept_share)
    assert metrics.points is not None and metrics.points.gt_points > 0 and 0 < metrics.points.fscore <= 1


def test_metrics_without_ground_truth_or_fusion(tmp_path):
    root = tmp_path / "scene"
    s = write_ring_scene(root, views=4, width=40, height=30, num_src=3)
    for gt in [root / "gt_points.ply", *(root / "gt_depths").iterdir()]:
        gt.unlink()
    (root / "gt_depths").rmdir()
    out = tmp_path / "out"
    (out / "depths").mkdir(parents=True)
    for v in range(4):
        write_pfm(out / "depths" / f"{v:08d}.pfm", s.depths[v].numpy())
    metrics = compute_metrics(load_scene(root), out)
    assert metrics.depth is None and metrics.points is None and metrics.fusion is None
    assert metrics.scene.points is None and all(v.kept_share is None and v.depth is None for v in metrics.views)
    assert json.loads((out / "metrics.json").read_text())["format_version"] == 1


# --- nr2 fuse ---------------------------------------------------------------------------------------------


def test_fuse_command_writes_cloud_and_metrics(ring, tmp_path):
    root, _ = ring
    runner = CliRunner()
    out = tmp_path / "fused"
    res = runner.invoke(
        build_app(), ["fuse", str(root), str(root / "gt_fused_input"), "--out", str(out), "--fusion", "d2hc", "--json"]
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["fusion"]["mode"] == "d2hc" and data["fusion"]["num_src"] == 10
    assert data["points"]["precision"] > 0.99
    assert (out / "points.ply").is_file() and (out / "metrics.json").is_file()
    res = runner.invoke(
        build_app(), ["fuse", str(root), str(root / "gt_fused_input"), "--out", str(out), "--fusion", "fixed",
                      "--prob", "0.5", "--voxel-size", "0.05", "--normals"]
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "points in" in res.stdout and "precision" in res.stdout
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["fusion"]["fixed_prob"] == 0.5 and saved["fusion"]["voxel_size"] == 0.05
    assert read_ply(out / "points.ply").normals is not None


def test_fuse_command_errors(ring, tmp_path):
    root, _ = ring
    runner = CliRunner()
    res = runner.invoke(build_app(), ["fuse", str(root), str(tmp_path), "--out", str(tmp_path / "o")])
    assert isinstance(res.exception, SceneError) and "no depth map" in str(res.exception)
    assert classify(res.exception) == (EXIT_SCENE, "bad scene")
    res = runner.invoke(build_app(), ["fuse", str(root), str(root), "--out", str(tmp_path), "--fusion", "max"])
    assert isinstance(res.exception, ConfigError) and "'max'" in str(res.exception)
    assert classify(res.exception) == (EXIT_CONFIG, "bad configuration")


def test_metrics_sit_below_the_harness_and_fusion() -> None:
    """The scoring primitives and metrics.json import neither the evaluation harness, fusion nor torch."""
    code = ("import sys, mvs.metrics.report, mvs.metrics.depth, mvs.metrics.scores\n"
            "print(sorted(m for m in ('mvs.evaluation', 'mvs.fusion', 'mvs.inference', 'torch') if m in sys.modules))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "[]", run.stdout + run.stderr
