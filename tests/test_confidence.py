"""The calibrated confidence of the online winner-take-all: probability mass around the winner."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvs.errors import ConfigError
from mvs.geometry import relative_projection
from mvs.inference import DepthEstimator, InferenceOptions, OnlineWTA
from mvs.io.cams import Camera
from mvs.model import NR2Config, build_model
from mvs.model.features import standardize_images


def _stream(weights: list[list[float]]) -> OnlineWTA:
    """Feed one pixel per row of unnormalised probabilities (logits = log weights); returns the WTA."""
    logits = torch.log(torch.tensor(weights, dtype=torch.float32))  # (pixels, D)
    wta = OnlineWTA(radius=1, mass_radius=2)
    for k in range(logits.shape[1]):
        wta.update(logits[:, k].view(1, 1, -1))
    return wta


def test_mass_matches_hand_computed_values() -> None:
    # Sums are 16, so probabilities are weights / 16.
    wta = _stream([
        [1, 1, 2, 8, 2, 1, 1],  # winner in the middle: (1 + 2 + 8 + 2 + 1) / 16
        [8, 4, 2, 1, 1, 0, 0],  # winner at the first plane: (8 + 4 + 2) / 16
        [4, 2, 1, 0, 0, 1, 8],  # the winner moves to the last plane: (0 + 1 + 8) / 16 with 0 = log 0
        [2, 2, 4, 4, 2, 1, 1],  # a tie: the first of the tied planes wins: (2 + 2 + 4 + 4 + 2) / 16
    ])
    mass = wta.mass()[0, 0]
    _, conf, _, _ = wta.result()
    assert mass.tolist() == pytest.approx([14 / 16, 14 / 16, 9 / 16, 14 / 16], abs=1e-6)
    assert conf[0, 0].tolist() == pytest.approx([8 / 16, 8 / 16, 8 / 16, 4 / 16], abs=1e-6)


def test_mass_with_radius_zero_is_the_max_probability() -> None:
    torch.manual_seed(1)
    logits = torch.randn(1, 9, 3, 4) * 3
    wta = OnlineWTA(radius=1, mass_radius=0)
    for k in range(9):
        wta.update(logits[:, k])
    assert torch.allclose(wta.mass(), wta.result()[1], atol=1e-6)


@pytest.mark.parametrize(("refine", "mass_radius"), [(0, 2), (1, 2), (3, 1), (2, 2)])
def test_mass_equals_full_softmax_on_random_logits(refine: int, mass_radius: int) -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 29, 5, 7) * 4
    wta = OnlineWTA(radius=refine, mass_radius=mass_radius)
    for k in range(logits.shape[1]):
        wta.update(logits[:, k])
    index, conf, _, refined = wta.result()
    prob = logits.softmax(1)
    ks = torch.arange(29).view(1, -1, 1, 1)
    near = (ks - index.unsqueeze(1)).abs() <= mass_radius
    assert torch.allclose(wta.mass(), (prob * near).sum(1), atol=1e-5)
    # The wider kept window leaves the refinement as it was.
    near_r = ((ks - index.unsqueeze(1)).abs() <= refine).float()
    expected = (prob * near_r * ks).sum(1) / (prob * near_r).sum(1)
    assert torch.allclose(refined, expected, atol=1e-5)
    assert torch.allclose(conf, prob.max(1).values, atol=1e-5)


def test_mass_needs_its_radius_and_an_update() -> None:
    with pytest.raises(ValueError, match="mass_radius"):
        OnlineWTA(radius=1).mass()
    with pytest.raises(ValueError, match="before any update"):
        OnlineWTA(radius=1, mass_radius=2).mass()
    with pytest.raises(ConfigError, match="mass radius"):
        OnlineWTA(radius=1, mass_radius=-1)


def test_confidence_options_are_validated() -> None:
    with pytest.raises(ConfigError, match="confidence must be one of"):
        InferenceOptions(confidence="entropy")
    with pytest.raises(ConfigError, match="confidence_radius"):
        InferenceOptions(confidence="mass", confidence_radius=-1)
    assert InferenceOptions().confidence == "max" and InferenceOptions().confidence_radius == 2


def _camera(tx: float) -> Camera:
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])
    E = np.eye(4)
    E[0, 3] = tx
    return Camera(K=K, cam_T_world=E, depth_min=1.0, depth_max=5.0)


def test_estimator_mass_confidence_equals_the_full_volume() -> None:
    torch.manual_seed(0)
    model = build_model(NR2Config(block_size=4)).eval()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (16, 24, 3), dtype=np.uint8) for _ in range(3)]
    txs = (0.0, -0.2, 0.3)
    results = {}
    for confidence in ("max", "mass"):
        est = DepthEstimator(model, InferenceOptions(num_depth=11, precision="fp32", device="cpu",
                                                     confidence=confidence, confidence_radius=1))
        for v, tx in enumerate(txs):
            est.add_view(v, images[v], _camera(tx))
        results[confidence] = est.estimate(0, [1, 2])
    stacked = torch.stack([torch.from_numpy(im).permute(2, 0, 1) for im in images]).unsqueeze(0)
    T = torch.stack([torch.from_numpy(relative_projection(_camera(tx), _camera(0.0))).float()
                     for tx in txs[1:]]).unsqueeze(0)
    with torch.no_grad():
        full = model(standardize_images(stacked), T, est.hypotheses(0))
    prob = full.softmax(1)[0]
    ks = torch.arange(11).view(-1, 1, 1)
    near = (ks - prob.argmax(0, keepdim=True)).abs() <= 1
    assert np.allclose(results["mass"].confidence, (prob * near).sum(0).numpy(), atol=1e-5)
    assert np.allclose(results["max"].confidence, prob.max(0).values.numpy(), atol=1e-5)
    assert np.array_equal(results["mass"].depth, results["max"].depth)
    assert (results["mass"].confidence >= results["max"].confidence - 1e-6).all()
    assert not math.isclose(float(results["mass"].confidence.mean()), float(results["max"].confidence.mean()))


def test_online_wta_over_a_volume_is_the_plane_by_plane_stream() -> None:
    logits = torch.randn(2, 12, 3, 4, generator=torch.Generator().manual_seed(5)).half()
    streamed = OnlineWTA(3, 2)
    for k in range(12):
        streamed.update(logits[:, k].float())
    whole = OnlineWTA.over(logits, 3, 2)
    for a, b in zip(whole.result(), streamed.result(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(whole.mass(), streamed.mass())
