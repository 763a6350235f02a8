"""An empty point cloud is said loudly: in the ``nr2 reconstruct`` summary, in ``metrics.json`` and in
the progress message the service writes to the job log, with the likely causes (issue 11)."""

from __future__ import annotations

import json

import torch
from scene_factory import write_scene
from typer.testing import CliRunner

from mvs.model import NR2Config, build_model
from mvs.model.checkpoint import save_checkpoint
from mvs.pipeline import EMPTY_CLOUD_WARNING, ReconstructParams, reconstruct
from nr2_cli.app import build_app


def _two_views(tmp_path):
    """Two views, one source each: the nr2 fusion needs two consistent sources, so it keeps nothing."""
    root = tmp_path / "scene"
    write_scene(root, num_views=2, size=(64, 48), num_src=1)
    torch.manual_seed(0)
    checkpoint = tmp_path / "tiny.pt"
    save_checkpoint(checkpoint, build_model(NR2Config(block_size=4)))
    return root, checkpoint


def test_an_empty_cloud_is_a_warning_everywhere(tmp_path) -> None:
    root, checkpoint = _two_views(tmp_path)
    events = []
    params = ReconstructParams(num_depth=8, max_dim=48, precision="fp32", device="cpu", num_src=1)
    result = reconstruct(root, tmp_path / "out", params, checkpoint=checkpoint, progress=events.append)
    assert result.fusion.points == 0
    assert result.metrics.warnings == [EMPTY_CLOUD_WARNING]
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["warnings"] == [EMPTY_CLOUD_WARNING] and "Likely causes" in EMPTY_CLOUD_WARNING
    assert any(e.stage == "metrics" and e.message.startswith("warning: the fused point cloud is empty") for e in events)

    res = CliRunner().invoke(
        build_app(),
        ["reconstruct", str(root), "--out", str(tmp_path / "cli"), "--checkpoint", str(checkpoint),
         "--num-depth", "8", "--max-dim", "48", "--precision", "fp32", "--num-src", "1"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "WARNING" in res.stderr and "point cloud is empty (0 points)" in " ".join(res.stderr.split())
