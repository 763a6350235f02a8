"""The depth pipeline and ``nr2 reconstruct`` on small generated scenes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scene_factory import write_scene
from typer.testing import CliRunner

from mvs.errors import CheckpointError, ConfigError, SceneError
from mvs.io.cams import read_cam
from mvs.io.pfm import read_pfm
from mvs.model import NR2Config, build_model
from mvs.model.checkpoint import load_model, save_checkpoint
from mvs.pipeline import Canceled, ReconstructParams, reconstruct, reconstruct_depths, view_done
from nr2_cli.app import build_app

TINY = NR2Config(block_size=4)
PARAMS = ReconstructParams(num_depth=8, max_dim=48, precision="fp32", device="cpu", num_src=2)


@pytest.fixture()
def checkpoint(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, build_model(TINY))
    return path


@pytest.fixture()
def scene(tmp_path):
    root = tmp_path / "scene"
    write_scene(root, num_views=4, size=(64, 48))
    return root


def test_depth_stage_writes_the_layout_at_the_processed_resolution(scene, checkpoint, tmp_path) -> None:
    out = tmp_path / "out"
    events = []
    _, report = reconstruct_depths(scene, out, PARAMS, checkpoint=checkpoint, progress=events.append)
    assert sorted(report.view_seconds) == [0, 1, 2, 3]
    for v in range(4):
        depth = read_pfm(out / "depths" / f"{v:08d}.pfm")
        conf = read_pfm(out / "confidence" / f"{v:08d}.pfm")
        cam = read_cam(out / "cams" / f"{v:08d}_cam.txt")
        assert depth.shape == conf.shape == (32, 48)  # 64x48 -> 48x36 for max_dim 48 -> multiples of 8
        assert np.all((depth >= cam.depth_min * 0.999) & (depth <= cam.depth_max * 1.001))
        assert np.all((conf > 0) & (conf <= 1))
        assert cam.K[0, 0] == pytest.approx(read_cam(scene / "cams" / f"{v:08d}_cam.txt").K[0, 0] * 48 / 64)
        assert (out / "previews" / f"{v:08d}_depth.png").is_file()
    done = [e.views_done for e in events if e.stage == "depth"]
    assert done == sorted(done) and done[-1] == 4


def test_rerun_skips_finished_views_and_subset(scene, checkpoint, tmp_path) -> None:
    out = tmp_path / "out"
    model, _ = load_model(checkpoint)
    _, first = reconstruct_depths(scene, out, PARAMS, model=model)
    (out / "depths" / "00000002.pfm").unlink()
    assert not view_done(out, 2)
    _, second = reconstruct_depths(scene, out, PARAMS, model=model)
    assert sorted(second.view_seconds) == [2] and sorted(second.skipped) == [0, 1, 3]
    sub = tmp_path / "sub"
    _, third = reconstruct_depths(scene, sub, ReconstructParams(**{**PARAMS.__dict__, "views": (1, 3)}), model=model)
    assert sorted(third.view_seconds) == [1, 3]
    assert sorted(p.name for p in (sub / "depths").iterdir()) == ["00000001.pfm", "00000003.pfm"]
    with pytest.raises(SceneError, match="7"):
        reconstruct_depths(scene, sub, ReconstructParams(**{**PARAMS.__dict__, "views": (1, 7)}), model=model)


def test_cancel_is_checked_between_views(scene, checkpoint, tmp_path) -> None:
    calls = []

    def should_cancel() -> bool:
        calls.append(1)
        return len(calls) > 2

    with pytest.raises(Canceled, match="2 of 4"):
        reconstruct_depths(scene, tmp_path / "out", PARAMS, checkpoint=checkpoint, should_cancel=should_cancel)
    assert sum(view_done(tmp_path / "out", v) for v in range(4)) == 2


def test_bad_inputs_are_refused_before_computation(scene, checkpoint, tmp_path) -> None:
    (scene / "cams" / "00000001_cam.txt").unlink()
    with pytest.raises(SceneError, match="00000001"):
        reconstruct_depths(scene, tmp_path / "out", PARAMS, checkpoint=checkpoint)
    assert not (tmp_path / "out").exists()
    with pytest.raises(ConfigError, match="fusion"):
        ReconstructParams(fusion="magic")
    with pytest.raises(ConfigError, match="num_depth"):
        ReconstructParams(num_depth=1)


def test_the_fixed_fusion_thresholds_reach_the_fusion(scene, checkpoint, tmp_path) -> None:
    """fusion=fixed with a job's own thresholds (docs/MODEL.md's calibrated ones) fuses with exactly those."""
    from dataclasses import replace

    loose = replace(PARAMS, fusion="fixed", fixed_rel_depth=0.2, fixed_reproj_px=20.0, fixed_min_views=1,
                    fixed_prob=0.0)
    result = reconstruct(scene, tmp_path / "loose", loose, checkpoint=checkpoint)
    used = result.fusion.params
    assert (used.mode, used.fixed_rel_depth, used.fixed_reproj_px, used.fixed_min_views, used.fixed_prob) == (
        "fixed", 0.2, 20.0, 1, 0.0)
    strict = replace(loose, fixed_min_views=3, fixed_prob=0.9, fixed_rel_depth=1e-4, fixed_reproj_px=0.01)
    kept = reconstruct(scene, tmp_path / "loose", strict, checkpoint=checkpoint).fusion.points  # same depth maps
    assert result.fusion.points > kept


def test_cli_reconstruct(scene, checkpoint, tmp_path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(build_app(), ["reconstruct", str(scene), "--out", str(out), "--checkpoint", str(checkpoint),
                                      "--num-depth", "8", "--max-dim", "48", "--precision", "fp32", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    assert summary["views_computed"] == [0, 1, 2, 3]
    assert (out / "depths" / "00000003.pfm").is_file()
    assert (out / "points.ply").is_file() and (out / "metrics.json").is_file()
    metrics = json.loads((out / "metrics.json").read_text())
    assert len(metrics["views"]) == 4 and summary["points"] == metrics["scene"]["points"]


def test_cli_refuses_a_checkpoint_of_another_network(scene, tmp_path) -> None:
    payload = {"format_version": 1, "config": {"feature_channels": 32, "bogus": 1}, "state_dict": {}}
    torch.save(payload, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="invalid network config"):
        load_model(tmp_path / "other.pt")
    runner = CliRunner()
    res = runner.invoke(build_app(), ["reconstruct", str(scene), "--out", str(tmp_path / "o"), "--checkpoint",
                                      str(tmp_path / "other.pt")])
    assert res.exit_code != 0
    assert isinstance(res.exception, CheckpointError)


def test_cli_refinement_radius_reaches_the_depth(scene, checkpoint, tmp_path) -> None:
    runner = CliRunner()
    depths = {}
    for radius in ("0", "3"):
        out = tmp_path / f"r{radius}"
        res = runner.invoke(build_app(), ["reconstruct", str(scene), "--out", str(out), "--checkpoint",
                                          str(checkpoint), "--num-depth", "8", "--max-dim", "48", "--precision",
                                          "fp32", "--views", "0,1", "--refine-radius", radius,
                                          "--smoothing", "none"])
        assert res.exit_code == 0, res.output
        depths[radius] = read_pfm(out / "depths" / "00000000.pfm")
    planes = np.unique(depths["0"])
    assert len(planes) <= 8  # radius 0: the argmax, one of the 8 plane depths
    assert len(np.unique(depths["3"])) > 8 * len(planes)  # refined: between the planes
    res = runner.invoke(build_app(), ["reconstruct", str(scene), "--out", str(tmp_path / "bad"), "--checkpoint",
                                      str(checkpoint), "--refine-radius", "-1"])
    assert res.exit_code != 0 and "refine_radius must be >= 0" in str(res.exception) + res.output


def test_cli_smoothing_reaches_the_depth(scene, checkpoint, tmp_path) -> None:
    runner = CliRunner()
    depths = {}
    for smoothing in ("none", "wls"):
        out = tmp_path / smoothing
        res = runner.invoke(build_app(), ["reconstruct", str(scene), "--out", str(out), "--checkpoint",
                                          str(checkpoint), "--num-depth", "8", "--max-dim", "48", "--precision",
                                          "fp32", "--views", "0,1", "--smoothing", smoothing,
                                          "--smoothing-lambda", "50", "--smoothing-min-confidence", "0.9"])
        assert res.exit_code == 0, res.output
        depths[smoothing] = read_pfm(out / "depths" / "00000000.pfm")
    # Smoothing moves the depth and makes it smoother (its neighbour differences shrink).
    assert not np.allclose(depths["none"], depths["wls"])
    roughness = {k: np.abs(np.diff(v, axis=1)).mean() + np.abs(np.diff(v, axis=0)).mean() for k, v in depths.items()}
    assert roughness["wls"] < roughness["none"]
    res = runner.invoke(build_app(), ["reconstruct", str(scene), "--out", str(tmp_path / "bad"), "--checkpoint",
                                      str(checkpoint), "--smoothing", "median"])
    assert res.exit_code != 0 and "smoothing must be one of" in str(res.exception) + res.output
