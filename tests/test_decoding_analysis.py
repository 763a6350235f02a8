"""The harness of the decoding analyses (scripts/refine_radius.py, scripts/smoothing_grid.py): per-kind tables,
resumable per-scene runs, and the smoothing grid end to end on a small generated scene."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from mvs.evaluation import kind_table, resumable_scenes
from mvs.synth import generate_scene

ROOT = Path(__file__).resolve().parents[1]


def _figures(value: float) -> dict[str, float]:
    return {k: value for k in ("abs_rel_capped", "within_1", "within_2", "within_5", "within_10")}


def test_kind_table_means_per_kind_and_overall() -> None:
    results = {"indoor_1": {"a": _figures(0.1)}, "indoor_2": {"a": _figures(0.3)}, "object_1": {"a": _figures(0.5)}}
    lines = kind_table(results, ["a"], "variant")
    assert lines[0].startswith("| kind | variant | scenes |")
    assert lines[2] == "| indoor | a | 2 | 20.00 | 20.00 | 20.00 | 20.00 | 20.00 |"
    assert lines[3] == "| object | a | 1 | 50.00 | 50.00 | 50.00 | 50.00 | 50.00 |"
    assert lines[4] == "| all | a | 3 | 30.00 | 30.00 | 30.00 | 30.00 | 30.00 |"


def _scenes(root: Path, names: list[str]) -> Path:
    for name in names:  # find_scenes needs the layout's files, not their content
        scene = root / name
        (scene / "images").mkdir(parents=True)
        (scene / "cams").mkdir()
        (scene / "pair.txt").write_text("0\n")
    return root


def test_resumable_scenes_skips_what_is_done_and_restarts_on_other_settings(tmp_path) -> None:
    root = _scenes(tmp_path / "scenes", ["object_1", "object_2"])
    out = tmp_path / "out.json"
    calls: list[str] = []

    def run(folder: Path) -> dict:
        calls.append(folder.name)
        return {"x": _figures(0.5)}

    first = resumable_scenes([root], out, {"num_depth": 8}, run)
    assert sorted(first) == ["object_1", "object_2"] and sorted(calls) == ["object_1", "object_2"]
    assert json.loads(out.read_text())["num_depth"] == 8
    calls.clear()
    again = resumable_scenes([root], out, {"num_depth": 8}, run)
    assert again == first and calls == []  # resumed: nothing to run
    resumable_scenes([root], out, {"num_depth": 16}, run)
    assert sorted(calls) == ["object_1", "object_2"]  # other settings: run again


def test_smoothing_grid_scores_every_setting_and_reuses_its_cache(tmp_path) -> None:
    scenes = tmp_path / "scenes"
    generate_scene(scenes / "indoor_3200000", seed=3_200_000, kind="indoor", views=3, size=(64, 48))
    cache, out = tmp_path / "cache", tmp_path / "grid.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "smoothing_grid.py"), "--scenes", str(scenes), "--num-depth", "16",
           "--num-src", "2", "--lam", "0", "0.5", "--sigma", "24", "--min-confidence", "0.35",
           "--keep-confidence", "2", "--cache", str(cache), "--json", str(out)]
    first = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    assert "chosen:" in first.stdout
    data = json.loads(out.read_text())
    figures = data["scenes"]["indoor_3200000"]
    assert set(figures) == {"none", "lam=0 sigma=24 min_conf=0.35 keep=2", "lam=0.5 sigma=24 min_conf=0.35 keep=2"}
    assert figures["lam=0 sigma=24 min_conf=0.35 keep=2"] == figures["none"]  # lambda 0: the network's depth
    assert figures["lam=0.5 sigma=24 min_conf=0.35 keep=2"] != figures["none"]
    assert (cache / "indoor_3200000.npz").is_file()
    out.unlink()
    subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)  # from the cache
    assert json.loads(out.read_text())["scenes"] == data["scenes"]
