"""Depth evaluation: hand-computed figures, ground-truth resampling, the evaluate loop and ``nr2 evaluate``."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from plane_scene import plane_depth, write_plane_scene
from typer.testing import CliRunner

from mvs.errors import CheckpointError, ConfigError, MVSError, SceneError, ShapeError
from mvs.evaluation import DepthPrediction, NCCMethod, NetworkMethod, evaluate, find_scenes
from mvs.io.cams import Camera
from mvs.metrics.scores import DepthScores, depth_scores, resample_gt
from mvs.model.checkpoint import save_checkpoint
from mvs.model.config import NR2Config
from mvs.model.nr2net import build_model
from mvs.scene import prepare_view
from nr2_cli.app import build_app

SLANT = (0.3, 0.0, 1.0)


def camera(width: int, height: int, focal: float = 50.0) -> Camera:
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K=K, cam_T_world=np.eye(4), depth_min=1.0, depth_max=4.0)


def test_depth_scores_hand_computed():
    gt = np.array([[1.0, 2.0, 4.0], [0.0, np.nan, 5.0]], dtype=np.float32)
    pred = np.array([[1.005, 2.06, 0.0], [3.0, 1.0, np.inf]], dtype=np.float32)
    scores = depth_scores(pred, gt)
    # Scored pixels: gt 1, 2, 4, 5 (0 and NaN are unknown). Relative errors 0.005, 0.03, and 1 for the
    # two missing predictions (0 and inf).
    assert scores.pixels == 4
    assert scores.covered == 2
    figures = scores.figures()
    assert figures["abs_rel"] == pytest.approx((0.005 + 0.03 + 1 + 1) / 4, abs=1e-6)
    assert figures["within_1"] == pytest.approx(1 / 4)
    assert figures["within_2"] == pytest.approx(1 / 4)
    assert figures["within_5"] == pytest.approx(2 / 4)
    assert figures["coverage"] == pytest.approx(2 / 4)


def test_scores_of_disjoint_pixels_add_up():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 3, size=(6, 8))
    pred = gt * rng.uniform(0.95, 1.05, size=gt.shape)
    whole = depth_scores(pred, gt)
    parts = depth_scores(pred[:, :3], gt[:, :3]) + depth_scores(pred[:, 3:], gt[:, 3:])
    assert parts.pixels == whole.pixels == 48
    assert parts.below == whole.below
    assert parts.rel_sum == pytest.approx(whole.rel_sum)
    assert whole.abs_rel == pytest.approx(float(np.mean(np.abs(pred - gt) / gt)))


def test_empty_scores_are_nan_and_bad_input_is_refused():
    empty = depth_scores(np.ones((2, 2)), np.zeros((2, 2)))
    assert empty.pixels == 0
    assert all(math.isnan(v) for v in empty.figures().values())
    with pytest.raises(ConfigError, match="threshold"):
        DepthScores().within(0.03)
    with pytest.raises(ShapeError, match="gt"):
        depth_scores(np.ones((2, 3)), np.ones((3, 2)))
    with pytest.raises(ShapeError, match="depth"):
        depth_scores(np.ones((2, 3, 1)), np.ones((2, 3)))


def test_resample_gt_same_camera_is_identity():
    gt = np.arange(12, dtype=np.float32).reshape(3, 4)
    cam = camera(4, 3)
    np.testing.assert_array_equal(resample_gt(gt, cam, cam, (4, 3)), gt)


def test_resample_gt_to_a_third_takes_the_block_centres():
    gt = np.random.default_rng(1).uniform(1, 2, size=(9, 12)).astype(np.float32)
    gt_cam = camera(12, 9)
    pred_cam = gt_cam.scaled(1 / 3, 1 / 3)
    np.testing.assert_array_equal(resample_gt(gt, gt_cam, pred_cam, (4, 3)), gt[1::3, 1::3])


def test_resample_gt_to_half_reads_inside_each_block():
    small = np.random.default_rng(2).uniform(1, 2, size=(3, 4)).astype(np.float32)
    gt = np.kron(small, np.ones((2, 2), dtype=np.float32))
    gt_cam = camera(8, 6)
    np.testing.assert_array_equal(resample_gt(gt, gt_cam, gt_cam.scaled(0.5, 0.5), (4, 3)), small)


def test_resample_gt_outside_the_map_is_unknown():
    gt = np.random.default_rng(3).uniform(1, 2, size=(3, 5)).astype(np.float32)
    gt_cam = camera(5, 3)
    shifted = gt_cam.cropped(-2, 0)  # prediction pixel u sees ground-truth pixel u - 2
    out = resample_gt(gt, gt_cam, shifted, (5, 3))
    np.testing.assert_array_equal(out[:, :2], 0)
    np.testing.assert_array_equal(out[:, 2:], gt[:, :3])


def perfect_method(max_dim: int, shift: int = 0):
    """The analytic depth of the slanted plane at the prediction's resolution, optionally shifted by pixels."""

    def method(scene, view_ids):
        for view_id in view_ids:
            image, cam = prepare_view(scene, view_id, max_dim)
            normal = np.asarray(SLANT) / np.linalg.norm(SLANT)
            depth = plane_depth(cam, (image.shape[1], image.shape[0]), normal, 2.0).astype(np.float32)
            yield DepthPrediction(view_id, np.roll(depth, shift, axis=1), cam, 0.01)

    return method


def test_a_perfect_prediction_scores_perfectly_at_any_resolution(tmp_path):
    normal = tuple(np.asarray(SLANT) / np.linalg.norm(SLANT))
    root = write_plane_scene(tmp_path / "slanted", seed=4, gt_scale=3, normal=normal)
    table = evaluate([root], {"half": perfect_method(32), "full": perfect_method(64), "off": perfect_method(64, 3)})
    half, full, off = (table.result(root, m).scores for m in ("half", "full", "off"))
    assert (half.pixels, full.pixels) == (3 * 32 * 24, 3 * 64 * 48)  # compared at the prediction's resolution
    assert half.coverage == full.coverage == 1.0
    # At full resolution each prediction pixel reads the centre of its 3x3 ground-truth block: exact.
    assert full.abs_rel < 1e-6
    # At half resolution it reads a ground-truth pixel at most half a ground-truth pixel away.
    assert half.abs_rel < 2e-3 and half.within(0.01) == 1.0
    # Three pixels off (the depth changes by about 0.5 % per pixel) is caught: the comparison is aligned.
    assert off.abs_rel > 0.01 and off.within(0.01) == 0.0


def test_evaluate_ncc_on_two_scenes(tmp_path):
    a = write_plane_scene(tmp_path / "set" / "a", seed=5)
    b = write_plane_scene(tmp_path / "set" / "b", seed=6, gt_scale=2, offset=2.3)
    lines = []
    table = evaluate([a, b], {"ncc": NCCMethod(num_depth=48, max_dim=64)}, progress=lines.append, settings={"x": 1})
    assert table.scenes == [a, b] and table.methods == ["ncc"]
    assert len(lines) == 6 and "a: ncc view 0" in lines[0]
    for root in (a, b):
        result = table.result(root, "ncc")
        assert result.views == (0, 1, 2)
        assert result.scores.pixels == 3 * 64 * 48
        assert result.scores.within(0.05) > 0.8
        assert result.seconds > 0
    overall = table.overall("ncc")
    ra, rb = table.result(a, "ncc").scores, table.result(b, "ncc").scores
    assert overall["abs_rel"] == pytest.approx((ra.abs_rel + rb.abs_rel) / 2)
    assert overall["within_2"] == pytest.approx((ra.within(0.02) + rb.within(0.02)) / 2)
    assert overall["views"] == 6 and overall["scenes"] == 2

    out = tmp_path / "eval.json"
    table.write_json(out)
    data = json.loads(out.read_text())
    assert data["settings"] == {"x": 1}
    assert [s["name"] for s in data["scenes"]] == ["a", "b"]
    assert data["overall"]["ncc"]["abs_rel"] == pytest.approx(overall["abs_rel"], abs=1e-6)
    assert data["scenes"][1]["methods"]["ncc"]["views"] == 3


def test_evaluate_refuses_bad_scenes_and_bad_methods(tmp_path):
    root = write_plane_scene(tmp_path / "scene", seed=7)
    with pytest.raises(ConfigError, match="no method"):
        evaluate([root], {})

    def wrong_pose(scene, view_ids):
        for view_id in view_ids:
            cam = scene.camera(view_id)
            moved = cam.cam_T_world.copy()
            moved[0, 3] += 0.1
            yield DepthPrediction(view_id, np.ones((48, 64), np.float32), Camera(cam.K, moved, 1.0, 4.0), 0.0)

    with pytest.raises(MVSError, match="pose differs"):
        evaluate([root], {"moved": wrong_pose})

    def lazy(scene, view_ids):
        yield DepthPrediction(0, np.ones((48, 64), np.float32), scene.camera(0), 0.0)

    with pytest.raises(MVSError, match=r"predicted views \[0\], expected \[0, 1, 2\]"):
        evaluate([root], {"lazy": lazy})

    (root / "gt_depths" / "00000001.pfm").unlink()
    partial = evaluate([root], {"perfect": perfect_method(64)})
    assert partial.result(root, "perfect").views == (0, 2)  # views without ground truth are left out

    shutil.rmtree(root / "gt_depths")
    with pytest.raises(SceneError, match="gt_depths"):
        evaluate([root], {"ncc": NCCMethod()})


def test_find_scenes(tmp_path):
    a = write_plane_scene(tmp_path / "set" / "a")
    b = write_plane_scene(tmp_path / "set" / "b")
    (tmp_path / "set" / "notes").mkdir()
    assert find_scenes([tmp_path / "set"]) == [a, b]
    assert find_scenes([b, tmp_path / "set"]) == [b, a]
    with pytest.raises(SceneError, match="does not exist"):
        find_scenes([tmp_path / "missing"])
    with pytest.raises(SceneError, match="found a file"):
        find_scenes([a / "pair.txt"])
    with pytest.raises(SceneError, match="nor a folder of scenes"):
        find_scenes([tmp_path / "set" / "notes"])


@pytest.fixture
def tiny_checkpoint(tmp_path):
    torch.manual_seed(0)
    cfg = NR2Config(feature_channels=8, lstm_hidden=(8, 8, 8, 8, 8), block_size=4)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, build_model(cfg))
    return path


def test_network_method_predicts_every_view(tmp_path, tiny_checkpoint):
    root = write_plane_scene(tmp_path / "scene", seed=8)
    method = NetworkMethod(tiny_checkpoint, num_depth=16, max_dim=64, device="cpu", precision="fp32")
    result = evaluate([root], {"tiny": method}).result(root, "tiny")
    assert result.views == (0, 1, 2)
    assert result.scores.coverage == 1.0  # the network predicts every pixel
    assert 0 <= result.scores.abs_rel < 1
    with pytest.raises(CheckpointError, match="not found"):
        NetworkMethod(tmp_path / "missing.pt")


def run_cli(*args: str):
    return CliRunner().invoke(build_app(), ["evaluate", *args])


def test_cli_prints_tables_and_writes_json(tmp_path, tiny_checkpoint):
    write_plane_scene(tmp_path / "set" / "a", seed=9)
    write_plane_scene(tmp_path / "set" / "b", seed=10, offset=2.2)
    out = tmp_path / "figures.json"
    common = ["--num-depth", "32", "--max-dim", "64", "--device", "cpu", "--precision", "fp32"]
    res = run_cli("--scenes", str(tmp_path / "set"), "--checkpoint", str(tiny_checkpoint), *common, "--json", str(out))
    assert res.exit_code == 0, res.output
    assert "scene a" in res.stdout and "scene b" in res.stdout and "overall" in res.stdout
    assert "tiny" in res.stdout and "ncc" in res.stdout
    data = json.loads(out.read_text())
    assert data["methods"] == ["ncc", "tiny"]
    assert data["settings"]["num_depth"] == 32
    assert data["settings"]["checkpoints"] == {"tiny": str(tiny_checkpoint)}
    assert data["overall"]["ncc"]["scenes"] == 2
    assert data["overall"]["ncc"]["within_5"] > 0.8
    assert data["overall"]["tiny"]["coverage"] == 1.0


def test_cli_json_to_stdout_with_labels_and_several_scene_folders(tmp_path, tiny_checkpoint):
    a = write_plane_scene(tmp_path / "a", seed=11)
    b = write_plane_scene(tmp_path / "b", seed=12)
    args = ["--scenes", str(a), str(b), "--no-ncc", "--checkpoint", str(tiny_checkpoint), "--label", "mine"]
    res = run_cli(*args, "--num-depth", "16", "--max-dim", "64", "--device", "cpu", "--json", "-")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["methods"] == ["mine"]
    assert [s["scene"] for s in data["scenes"]] == [str(a), str(b)]
    assert data["scenes"][0]["methods"]["mine"]["views"] == 3


@pytest.mark.parametrize(
    ("args", "error", "match"),
    [
        (["--no-ncc"], ConfigError, "nothing to evaluate"),
        (["--label", "x"], ConfigError, "--label given 1 time"),
        (["--label", "ncc", "--checkpoint", "c.pt"], ConfigError, "used twice"),
        (["--ncc-window", "4"], ConfigError, "window must be odd"),
        (["--checkpoint", "missing.pt"], CheckpointError, "not found"),
        ([], None, None),
    ],
)
def test_cli_refuses_bad_requests(tmp_path, args, error, match):
    root = write_plane_scene(tmp_path / "scene")
    if error is None:  # no scene at all
        res = run_cli()
        assert isinstance(res.exception, ConfigError) and "no scene given" in str(res.exception)
        return
    res = run_cli("--scenes", str(root), *args)
    assert isinstance(res.exception, error), res.output
    assert match in str(res.exception)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cli_refuses_an_unavailable_device_before_any_work(tmp_path):
    res = run_cli("--scenes", str(write_plane_scene(tmp_path / "scene")), "--device", "cuda")
    assert isinstance(res.exception, ConfigError) and "CUDA is not available" in str(res.exception)


def test_cli_missing_scene_is_a_scene_error(tmp_path):
    res = run_cli("--scenes", str(tmp_path / "nowhere"))
    assert isinstance(res.exception, SceneError)
    assert "does not exist" in str(res.exception)


def test_max_refs_limits_the_views_per_scene(tmp_path) -> None:
    scene = write_plane_scene(tmp_path / "plane")
    table = evaluate([scene], {"ncc": NCCMethod(num_depth=16, max_dim=64)}, max_refs=1)
    assert table.result(scene, "ncc").views == (0,)
    with pytest.raises(ConfigError, match="max_refs"):
        evaluate([scene], {"ncc": NCCMethod(num_depth=16, max_dim=64)}, max_refs=0)
