"""The engine on a CUDA device: the same depth as on the CPU (skipped without a GPU; benchmarks/gpu_check.sh)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvs.inference import DepthEstimator, InferenceOptions
from mvs.model.checkpoint import load_model
from mvs.synth import generate_sample

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def _estimate(device: str, precision: str, engine: str = "fast"):
    sample = generate_sample(3_000_000, kind="object", views=4, size=(96, 80))
    model, _ = load_model()
    est = DepthEstimator(model, InferenceOptions(num_depth=64, num_src=3, precision=precision, device=device,
                                                 engine=engine))
    for v, (image, cam) in enumerate(zip(sample.images, sample.cameras, strict=True)):
        est.add_view(v, image, cam)
    return est, est.estimate(0, [s for s, _ in sample.pairs[0]][:3])


def test_cuda_fp32_equals_the_cpu() -> None:
    _, cpu = _estimate("cpu", "fp32")
    for engine in ("fast", "reference"):
        est, gpu = _estimate("cuda", "fp32", engine)
        assert est.device.type == "cuda" and (est._fast is not None) == (engine == "fast")
        rel = np.abs(gpu.depth - cpu.depth) / cpu.depth
        # TF32 may be used by cuDNN convolutions: a looser tolerance than CPU-vs-CPU.
        assert np.median(rel) < 1e-3 and (rel < 0.01).mean() > 0.9
        assert np.abs(gpu.confidence - cpu.confidence).max() < 0.05


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_cuda_reduced_precision_stays_within_the_stated_tolerance(precision: str) -> None:
    _, ref = _estimate("cuda", "fp32")
    est, low = _estimate("cuda", precision)
    assert est.precision == precision
    rel = np.abs(low.depth - ref.depth) / ref.depth
    assert np.abs(low.confidence - ref.confidence).max() < 0.02
    assert np.median(rel) < 1e-3
    assert (rel < 0.01).mean() > 0.75


def test_cuda_peak_memory_is_flat_in_depth() -> None:
    peaks = []
    for depth in (32, 128):
        sample = generate_sample(3_000_000, kind="object", views=4, size=(96, 80))
        model, _ = load_model()
        est = DepthEstimator(model, InferenceOptions(num_depth=depth, num_src=3, precision="fp32", device="cuda"))
        for v, (image, cam) in enumerate(zip(sample.images, sample.cameras, strict=True)):
            est.add_view(v, image, cam)
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        est.estimate(0, [1, 2, 3])
        peaks.append(torch.cuda.max_memory_allocated())
    assert peaks[1] < 1.1 * peaks[0]


def test_cuda_smoothing_equals_the_cpu() -> None:
    from mvs.smoothing import SmoothingOptions, smooth_index

    gen = torch.Generator().manual_seed(4)
    index = torch.rand((2, 48, 64), generator=gen, dtype=torch.float64) * 60
    conf = torch.rand((2, 48, 64), generator=gen, dtype=torch.float64)
    image = torch.rand((2, 48, 64, 3), generator=gen, dtype=torch.float64) * 255
    opts = SmoothingOptions(max_iterations=5000, tolerance=1e-12)
    cpu = smooth_index(index, conf, image, opts)
    gpu = smooth_index(index.cuda(), conf.cuda(), image.cuda(), opts)
    assert gpu.device.type == "cuda"
    assert torch.allclose(gpu.cpu(), cpu, atol=1e-6)
