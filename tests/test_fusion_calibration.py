"""The fusion calibration (scripts/fusion_grid.py) and the demo's use of its choice (scripts/demo.sh)."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

from api_schemas.jobs import JobParams

ROOT = Path(__file__).resolve().parents[1]
DEMO_CALIBRATION = ROOT / "docs" / "eval" / "fusion_calibration_object_320_raw_fine.json"


def _grid_module():
    spec = importlib.util.spec_from_file_location("fusion_grid", ROOT / "scripts" / "fusion_grid.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _key(setting: dict) -> tuple:
    return tuple(sorted(setting.items()))


def test_fine_grid_adds_one_view_settings_to_the_coarse_grid_without_repeats() -> None:
    fg = _grid_module()
    coarse = [_key(fg.label(p)) for p in fg.grid()]
    fine = [_key(fg.label(p)) for p in fg.grid(fine=True)]
    assert len(set(coarse)) == len(coarse) and len(set(fine)) == len(fine)
    assert fine[: len(coarse)] == coarse
    added = [dict(k) for k in fine[len(coarse):]]
    assert added and all(s["mode"] == "fixed" and s["fixed_min_views"] == 1 for s in added)
    assert {s["fixed_prob"] for s in added} == {0.2, 0.3, 0.4, 0.5, 0.6}


def test_choose_takes_the_highest_recall_that_keeps_the_precision() -> None:
    fg = _grid_module()
    rows = [
        {"precision": 0.95, "recall": 0.30, "fscore": 0.46},
        {"precision": 0.91, "recall": 0.45, "fscore": 0.60},
        {"precision": 0.80, "recall": 0.70, "fscore": 0.75},  # best recall and F, precision too low
        {"precision": 0.90, "recall": 0.45, "fscore": 0.60},  # ties with row 1: the first one wins
    ]
    assert fg.choose(rows, 0.90) == 1
    assert fg.choose(rows, 0.96) == 2  # none reaches it: the best F-score


def _demo_calibrated_params(demo: str) -> dict[str, str]:
    block = re.search(r"calibrated\) FUSION_PARAMS=\((.*?)\) ;;", demo, re.S)
    assert block, "scripts/demo.sh has no calibrated FUSION_PARAMS"
    return dict(re.findall(r"--param (\w+)=(\S+)", block.group(1)))


def test_the_demo_fuses_with_the_setting_its_calibration_chose() -> None:
    demo = (ROOT / "scripts" / "demo.sh").read_text()
    submitted = _demo_calibrated_params(demo)
    params = dict(submitted)
    chosen = json.loads(DEMO_CALIBRATION.read_text())
    calibration, setting = chosen["calibration"], chosen["chosen"]["setting"]
    assert params.pop("smoothing") == calibration["smoothing"] == "none"
    assert params.pop("fusion") == setting.pop("mode") == "fixed"
    assert {k: float(v) for k, v in params.items()} == {k: float(v) for k, v in setting.items()}
    # The demo's scene is what the calibration was made for (and the job accepts the parameters).
    assert f"SIZE=${{DEMO_SIZE:-{calibration['size']}}}" in demo
    assert f"NUM_DEPTH=${{DEMO_NUM_DEPTH:-{calibration['num_depth']}}}" in demo
    assert f"VIEWS=${{DEMO_VIEWS:-{calibration['views']}}}" in demo
    assert calibration["kind"] == "object" and "KIND=${DEMO_KIND:-object}" in demo
    job = JobParams(**submitted, num_depth=calibration["num_depth"])
    assert job.fusion == "fixed" and job.smoothing == "none" and job.fixed_min_views == setting["fixed_min_views"]
