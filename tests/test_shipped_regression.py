"""The shipped network's output on a fixed small scene is pinned: a change of the weights, the network or
its loading that moves the depth or the confidence fails here (regenerate the expected values with
``scripts/regenerate_model_regression.py`` only when the shipped weights change on purpose)."""

from __future__ import annotations

import numpy as np
import torch
from shipped_regression import EXPECTED, checkpoint_sha256, run_case

from mvs.metrics.scores import depth_scores
from mvs.model.checkpoint import load_model


def _expected() -> dict[str, np.ndarray]:
    with np.load(EXPECTED) as z:
        return {k: z[k] for k in z.files}


def test_expected_values_belong_to_the_shipped_weights() -> None:
    stored = str(_expected()["checkpoint_sha256"])
    assert stored == checkpoint_sha256(), (
        "mvs/weights/nr2net.pt changed: if on purpose, run scripts/regenerate_model_regression.py and commit it")


def _matches(got: dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> bool:
    rel = np.abs(got["depth"] - expected["depth"]) / expected["depth"]
    # fp32 on the CPU: summation order may differ between builds and thread counts; a pixel whose two best
    # planes are nearly tied may flip, so 1 % of the pixels may move, the rest must stay put.
    conf_diff = np.abs(got["confidence"] - expected["confidence"])
    return (float(np.median(rel)) < 1e-5 and float(np.mean(rel < 1e-3)) > 0.99
            and float(np.mean(conf_diff < 1e-3)) > 0.99 and float(conf_diff.max()) < 0.05)


def test_shipped_network_output_is_pinned() -> None:
    expected = _expected()
    got = run_case()
    assert _matches(got, expected)
    # and the pinned output is a real depth map, not a constant
    assert depth_scores(expected["depth"], got["gt"]).within(0.05) > 0.3


def test_a_small_change_of_one_layer_is_caught() -> None:
    model, _ = load_model()
    with torch.no_grad():
        name, weight = next((n, p) for n, p in model.named_parameters() if n.startswith("regularizer") and p.ndim == 4)
        weight.mul_(1.05)
    assert not _matches(run_case(model), _expected()), name


