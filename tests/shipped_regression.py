"""The fixed case of the shipped-model regression test: a small generated scene and the network's output on it.

``tests/test_shipped_regression.py`` compares :func:`run_case` with ``tests/data/shipped_model_regression.npz``;
``scripts/regenerate_model_regression.py`` rewrites that file when the shipped weights change on purpose.
Import it from a test module in ``tests/`` as ``from shipped_regression import run_case``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from mvs.inference import DepthEstimator, InferenceOptions
from mvs.model.checkpoint import SHIPPED_CHECKPOINT, load_model
from mvs.model.nr2net import NR2Net
from mvs.synth import generate_sample

EXPECTED = Path(__file__).resolve().parent / "data" / "shipped_model_regression.npz"
SEED, KIND, VIEWS, SIZE = 3_100_000, "object", 3, (64, 48)  # seed outside training, validation and evaluation
OPTIONS = dict(num_depth=32, num_src=2, precision="fp32", device="cpu", confidence="max", smoothing="none")
"""The network alone (the paper's output): the edge-aware smoothing after it has tests of its own."""


def checkpoint_sha256(path: Path = SHIPPED_CHECKPOINT) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_case(model: NR2Net | None = None) -> dict[str, np.ndarray]:
    """Depth and confidence, (H, W) float32 each, of reference view 0 of the case (fp32 on the CPU),
    with the shipped model loaded from disk unless ``model`` is given; ``gt``: the ground truth."""
    sample = generate_sample(SEED, kind=KIND, views=VIEWS, size=SIZE)
    if model is None:
        model, _ = load_model()
    est = DepthEstimator(model, InferenceOptions(**OPTIONS))
    for v, (image, cam) in enumerate(zip(sample.images, sample.cameras, strict=True)):
        est.add_view(v, image, cam)
    result = est.estimate(0, [s for s, _ in sample.pairs[0]][: OPTIONS["num_src"]])
    return {"depth": result.depth, "confidence": result.confidence, "gt": sample.gt_depths[0]}
