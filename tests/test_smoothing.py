"""The edge-aware smoothing of depth maps (mvs.smoothing) and its place in the estimator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvs.errors import ConfigError, ShapeError
from mvs.inference import DepthEstimator, InferenceOptions
from mvs.model.checkpoint import load_model
from mvs.smoothing import SmoothingOptions, data_weights, edge_weights, smooth_index
from mvs.synth import generate_sample

H, W = 40, 56
TIGHT = dict(max_iterations=5000, tolerance=1e-12)
ALL = dict(keep_confidence=2.0)  # every pixel smoothed, whatever its confidence


def _plane() -> torch.Tensor:
    """(1, H, W) a slanted plane's plane index (affine in the pixel coordinates, as a plane's inverse depth)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return (10.0 + 0.3 * u + 0.2 * v)[None]


def _grey(value: float = 128.0) -> torch.Tensor:
    return torch.full((1, H, W, 3), value)


def test_a_hole_in_a_plane_is_filled_with_the_plane() -> None:
    truth = _plane()
    index = truth.clone()
    hole = torch.zeros_like(index, dtype=torch.bool)
    hole[:, 10:30, 15:40] = True
    index[hole] = 0.0  # the network's guess where it has no evidence: far off
    conf = torch.where(hole, torch.full_like(index, 0.05), torch.full_like(index, 0.9))
    out = smooth_index(index, conf, _grey(), SmoothingOptions(lam=10.0, sigma=16.0, min_confidence=0.3, **TIGHT))
    # Harmonic filling reproduces an affine map from its surroundings; the image border bends a slanted
    # surface a little (one-sided neighbours there: here 0.16 planes at 8 px from it, 0.2 at the border, for a
    # slope of 0.3 planes a pixel), against the 25 planes of the guess.
    assert float((out - truth)[hole].abs().max()) < 0.1
    assert float((out - truth).abs().max()) < 0.5
    # Without smoothing the guess stays.
    same = smooth_index(index, conf, _grey(), SmoothingOptions(lam=0.0))
    assert torch.equal(same, index)


def test_colour_edges_stop_the_smoothing() -> None:
    # Two surfaces side by side: left at index 20 (dark), right at index 60 (bright); the left surface's
    # pixels next to the edge are unsure and hold a wrong value.
    index = torch.full((1, H, W), 20.0, dtype=torch.float64)
    index[:, :, W // 2:] = 60.0
    image = _grey(40.0)
    image[:, :, W // 2:] = 200.0
    conf = torch.full_like(index, 0.9)
    conf[:, :, W // 2 - 6:W // 2] = 0.0
    index[:, :, W // 2 - 6:W // 2] = 55.0
    out = smooth_index(index, conf, image, SmoothingOptions(lam=10.0, sigma=16.0, min_confidence=0.3, **TIGHT))
    assert float((out[:, :, : W // 2] - 20.0).abs().max()) < 1e-3  # filled from its own side
    assert float((out[:, :, W // 2:] - 60.0).abs().max()) < 1e-3  # the other side untouched
    # With the colour ignored (a huge sigma) the fill mixes both sides.
    blind = smooth_index(index, conf, image, SmoothingOptions(lam=10.0, sigma=1e6, min_confidence=0.3, **TIGHT))
    assert float(blind[:, :, W // 2 - 1].mean()) > 30.0


def test_noise_is_reduced_and_agreeing_neighbours_are_left_alone() -> None:
    gen = torch.Generator().manual_seed(0)
    truth = torch.full((1, H, W), 30.0, dtype=torch.float64)
    noisy = truth + torch.randn(truth.shape, generator=gen, dtype=torch.float64)
    conf = torch.full_like(truth, 0.6)
    opts = SmoothingOptions(lam=10.0, sigma=16.0, min_confidence=0.3, **TIGHT, **ALL)
    out = smooth_index(noisy, conf, _grey(), opts)
    assert float((out - truth).abs().mean()) < 0.5 * float((noisy - truth).abs().mean())
    flat = smooth_index(truth, conf, _grey(), opts)
    assert float((flat - truth).abs().max()) < 1e-9


def test_pixels_from_keep_confidence_keep_the_networks_value() -> None:
    gen = torch.Generator().manual_seed(3)
    index = torch.rand((1, H, W), generator=gen, dtype=torch.float64) * 40
    conf = torch.rand((1, H, W), generator=gen, dtype=torch.float64)
    opts = SmoothingOptions(lam=10.0, sigma=16.0, min_confidence=0.3, keep_confidence=0.7, **TIGHT)
    out = smooth_index(index, conf, _grey(), opts)
    sure = conf >= 0.7
    assert torch.equal(out[sure], index[sure])
    assert float((out - index)[~sure].abs().mean()) > 1.0  # the others are smoothed


def test_a_batch_is_solved_as_its_images_one_by_one() -> None:
    gen = torch.Generator().manual_seed(1)
    index = torch.rand((2, H, W), generator=gen, dtype=torch.float64) * 50
    conf = torch.rand((2, H, W), generator=gen, dtype=torch.float64)
    image = torch.rand((2, H, W, 3), generator=gen, dtype=torch.float64) * 255
    image[1] = image[1] * 0.1  # flatter colours: more smoothing, a slower solve than the first image's
    opts = SmoothingOptions(lam=5.0, sigma=30.0, min_confidence=0.2, **ALL)  # the default stopping rule
    both = smooth_index(index, conf, image, opts)
    for b in range(2):
        alone = smooth_index(index[b:b + 1], conf[b:b + 1], image[b:b + 1], opts)
        # Each image stops at its own tolerance: the same iterations alone as in the batch.
        assert torch.allclose(both[b:b + 1], alone, rtol=0, atol=1e-9)


def test_the_solution_satisfies_the_normal_equations() -> None:
    gen = torch.Generator().manual_seed(2)
    index = torch.rand((1, 17, 23), generator=gen, dtype=torch.float64) * 50
    conf = torch.rand((1, 17, 23), generator=gen, dtype=torch.float64)
    image = torch.rand((1, 17, 23, 3), generator=gen, dtype=torch.float64) * 255
    opts = SmoothingOptions(lam=3.0, sigma=40.0, min_confidence=0.25, **TIGHT, **ALL)
    x = smooth_index(index, conf, image, opts)
    c = data_weights(conf, opts.min_confidence)
    wx, wy = edge_weights(image, opts.sigma)
    # (C + lam L) x - C y, with L built densely from the weights.
    n = 17 * 23
    L = torch.zeros((n, n), dtype=torch.float64)
    ids = torch.arange(n).view(17, 23)
    for (a, b), w in ((( ids[:, :-1], ids[:, 1:]), wx[0]), ((ids[:-1], ids[1:]), wy[0])):
        for i, j, weight in zip(a.flatten().tolist(), b.flatten().tolist(), w.flatten().tolist(), strict=True):
            L[i, i] += weight
            L[j, j] += weight
            L[i, j] -= weight
            L[j, i] -= weight
    A = torch.diag(c.flatten()) + opts.lam * L
    expected = torch.linalg.solve(A, c.flatten() * index.flatten())
    assert torch.allclose(x.flatten(), expected, atol=1e-6)


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ShapeError, match="image"):
        smooth_index(_plane(), torch.ones((1, H, W)), torch.zeros((1, H, W)))
    with pytest.raises(ShapeError, match="confidence"):
        smooth_index(_plane(), torch.ones((1, H, W + 1)), _grey())


def test_estimator_options() -> None:
    with pytest.raises(ConfigError, match="smoothing must be one of"):
        InferenceOptions(smoothing="median")
    with pytest.raises(ConfigError, match="smoothing_min_confidence must be <= 1"):
        InferenceOptions(smoothing_min_confidence=1.5)
    opts = InferenceOptions(smoothing_lambda=3.0, smoothing_sigma=9.0, smoothing_min_confidence=0.1,
                            smoothing_keep_confidence=0.5)
    assert opts.smoothing_options() == SmoothingOptions(lam=3.0, sigma=9.0, min_confidence=0.1, keep_confidence=0.5)


def test_estimator_smooths_the_networks_depth_and_keeps_its_confidence() -> None:
    sample = generate_sample(3_100_001, kind="indoor", views=3, size=(64, 48))
    model, _ = load_model()
    results = {}
    for smoothing in ("none", "wls"):
        est = DepthEstimator(model, InferenceOptions(num_depth=32, num_src=2, precision="fp32", device="cpu",
                                                      confidence="mass", smoothing=smoothing))
        for v, (image, cam) in enumerate(zip(sample.images, sample.cameras, strict=True)):
            est.add_view(v, image, cam)
        results[smoothing] = est.estimate(0, [1, 2])
    assert np.array_equal(results["none"].confidence, results["wls"].confidence)
    assert not np.allclose(results["none"].depth, results["wls"].depth)
    # Pixels the network is sure of move little; the others may move far.
    sure = results["none"].confidence >= 0.9
    moved = np.abs(results["wls"].depth - results["none"].depth) / results["none"].depth
    assert sure.any() and np.median(moved[sure]) < 0.01
