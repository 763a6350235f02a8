"""The depth benchmark's profile stages are the fast engine's named sections (a copy it cannot import)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from mvs.model.fast_sweep import SECTION_NAMES


def test_profile_sections_match_the_engines_sections() -> None:
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "depth_benchmark.py"
    spec = importlib.util.spec_from_file_location("depth_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.PROFILE_SECTIONS == ("feature net (per view)", *SECTION_NAMES, "online WTA")
