"""The shipped checkpoint loads with weights_only and gives depth far better than chance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvs.inference import DepthEstimator, InferenceOptions
from mvs.metrics.scores import depth_scores
from mvs.model.checkpoint import SHIPPED_CHECKPOINT, load_model, read_checkpoint
from mvs.synth import generate_sample

TEST_SEEDS = (3_000_000, 3_000_001, 3_000_002)  # neither training (< 1e6) nor the evaluation set (2e6 + k)


def test_shipped_checkpoint_is_weights_and_config_only() -> None:
    payload = read_checkpoint(SHIPPED_CHECKPOINT)
    assert set(payload) == {"format_version", "config", "state_dict", "meta"}
    assert payload["meta"]["trained_steps"] > 0
    model, _ = load_model()
    assert model.cfg.non_local


@pytest.mark.parametrize("seed,kind", list(zip(TEST_SEEDS, ("object", "indoor", "outdoor"), strict=True)))
def test_shipped_model_is_far_better_than_chance(seed: int, kind: str) -> None:
    sample = generate_sample(seed, kind=kind, views=4, size=(96, 80))
    model, _ = load_model()
    est = DepthEstimator(model, InferenceOptions(num_depth=64, num_src=3, precision="fp32", device="cpu"))
    for v, (image, cam) in enumerate(zip(sample.images, sample.cameras, strict=True)):
        est.add_view(v, image, cam)
    sources = [s for s, _ in sample.pairs[0]][:3]
    result = est.estimate(0, sources)
    gt = sample.gt_depths[0]
    net = depth_scores(result.depth, gt).figures()
    # Chance: a depth drawn uniformly in inverse depth over the same range, for every pixel.
    cam = sample.cameras[0]
    rng = np.random.default_rng(0)
    inv = rng.uniform(1 / cam.depth_max, 1 / cam.depth_min, size=gt.shape)
    chance = depth_scores((1 / inv).astype(np.float32), gt).figures()
    assert net["abs_rel"] < 0.75 * chance["abs_rel"], (net, chance)
    assert net["within_5"] > 2.5 * chance["within_5"], (net, chance)
    assert net["within_1"] > 2.5 * chance["within_1"], (net, chance)
    torch.set_num_threads(1)


# The stated tolerance of the reduced-precision mode (docs/benchmarks.md): against fp32, confidence within
# 0.02 everywhere, median relative depth difference below 0.1 %, and the mean relative error against the
# ground truth within 5 % of its fp32 value (+ 0.01). Pixels whose two best planes are almost tied may pick
# the other one (a flip), so the share of pixels within 1 % of fp32 is only required to stay above 75 %.
@pytest.mark.parametrize("seed,kind", [(3_000_000, "object"), (3_000_002, "outdoor")])
def test_bf16_depth_stays_within_the_stated_tolerance_of_fp32(seed: int, kind: str) -> None:
    sample = generate_sample(seed, kind=kind, views=4, size=(96, 80))
    model, _ = load_model()
    out = {}
    for precision in ("fp32", "bf16"):
        est = DepthEstimator(model, InferenceOptions(num_depth=64, num_src=3, precision=precision, device="cpu"))
        for v, (image, cam) in enumerate(zip(sample.images, sample.cameras, strict=True)):
            est.add_view(v, image, cam)
        out[precision] = est.estimate(0, [s for s, _ in sample.pairs[0]][:3])
    a, b = out["fp32"], out["bf16"]
    rel = np.abs(a.depth - b.depth) / a.depth
    assert np.abs(a.confidence - b.confidence).max() < 0.02
    assert np.median(rel) < 1e-3
    assert (rel < 0.01).mean() > 0.75
    gt = sample.gt_depths[0]
    err_a = depth_scores(a.depth, gt).figures()["abs_rel"]
    err_b = depth_scores(b.depth, gt).figures()["abs_rel"]
    assert abs(err_a - err_b) < 0.05 * err_a + 0.01
