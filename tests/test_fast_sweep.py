"""The fast inference sweep equals the reference sweep (NR2Net.sweep) on random-weight models.

Stated tolerance: logits within 1e-5 absolute of the reference (float32 rounding of a different order
of the same sums); depth maps through the estimator within 1e-5 relative.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvs.errors import ConfigError
from mvs.inference import DepthEstimator, InferenceOptions
from mvs.io.cams import Camera
from mvs.model import NR2Config, build_model
from mvs.model.fast_sweep import FastSweep, _Compiled, group_norm_nhwc, lstm_pointwise

ATOL = 1e-5


def _inputs(B: int = 2, N: int = 3, H: int = 16, W: int = 24, D: int = 11, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    ref = torch.randn(B, 32, H, W, generator=gen)
    src = torch.randn(B, N, 32, H, W, generator=gen)
    T = torch.eye(4).repeat(B, N, 1, 1)
    T[..., 0, 3] = torch.randn(B, N, generator=gen) * 3
    T[..., 1, 3] = torch.randn(B, N, generator=gen)
    depths = torch.linspace(1.0, 5.0, D).repeat(B, 1) * torch.linspace(1.0, 1.5, B).view(B, 1)
    return ref, src, T, depths


def _reference(model, ref, src, T, depths) -> torch.Tensor:
    N = src.shape[1]
    with torch.inference_mode():
        return torch.stack([logit for _, logit in model.sweep(ref, [src[:, i] for i in range(N)],
                                                              [T[:, i] for i in range(N)], depths)], 1)


def _fast(fs: FastSweep, ref, src, T, depths) -> torch.Tensor:
    with torch.inference_mode():
        return torch.stack([logit for _, logit in fs.sweep(ref, src, T, depths)], 1)


CONFIGS = [NR2Config(block_size=4), NR2Config(block_size=4, non_local_cell=2), NR2Config(block_size=6,
           non_local_cell=4), NR2Config(non_local=False)]


@pytest.mark.parametrize("cfg", CONFIGS, ids=["nl0", "nl2", "nl4", "baseline"])
@pytest.mark.parametrize("channels_last", [True, False])
def test_fast_sweep_equals_the_reference_sweep(cfg: NR2Config, channels_last: bool) -> None:
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    ref, src, T, depths = _inputs()  # D = 11: the last block is partial
    expected = _reference(model, ref, src, T, depths)
    got = _fast(FastSweep(model, channels_last=channels_last), ref, src, T, depths)
    assert got.shape == expected.shape == (2, 11, 16, 24)
    assert torch.allclose(got, expected, atol=ATOL), (got - expected).abs().max()


def test_chunked_warping_equals_one_chunk() -> None:
    torch.manual_seed(1)
    model = build_model(NR2Config(block_size=4)).eval()
    ref, src, T, depths = _inputs()
    whole = _fast(FastSweep(model), ref, src, T, depths)
    for chunk_bytes in (1, 2 * 3 * 32 * 16 * 24 * 4 * 3):  # one plane, three planes per chunk
        assert torch.allclose(_fast(FastSweep(model, chunk_bytes=chunk_bytes), ref, src, T, depths), whole, atol=ATOL)
    with pytest.raises(ValueError, match="chunk_bytes"):
        FastSweep(model, chunk_bytes=0)


def test_batched_references_equal_one_at_a_time() -> None:
    torch.manual_seed(2)
    model = build_model(NR2Config(block_size=4)).eval()
    ref, src, T, depths = _inputs(B=3)
    fs = FastSweep(model)
    batched = _fast(fs, ref, src, T, depths)
    for b in range(3):
        alone = _fast(fs, ref[b : b + 1], src[b : b + 1], T[b : b + 1], depths[b : b + 1])
        assert torch.allclose(batched[b : b + 1], alone, atol=ATOL)


def test_fused_weights_follow_new_parameters_after_refresh() -> None:
    torch.manual_seed(3)
    model = build_model(NR2Config(block_size=4)).eval()
    keys = {k: v.shape for k, v in model.state_dict().items()}
    fs = FastSweep(model)
    assert {k: v.shape for k, v in model.state_dict().items()} == keys  # nothing added to the checkpoint layout
    ref, src, T, depths = _inputs(B=1)
    with torch.no_grad():
        for p in model.regularizer.parameters():
            p.mul_(1.5)
    stale = _fast(fs, ref, src, T, depths)
    fs.refresh()
    fresh = _fast(fs, ref, src, T, depths)
    expected = _reference(model, ref, src, T, depths)
    assert torch.allclose(fresh, expected, atol=ATOL)
    assert not torch.allclose(stale, expected, atol=1e-3)


def test_group_norm_nhwc_equals_group_norm() -> None:
    torch.manual_seed(4)
    for channels, groups in ((4, 2), (16, 2), (8, 8)):
        norm = torch.nn.GroupNorm(groups, channels)
        with torch.no_grad():
            norm.weight.uniform_(0.5, 1.5)
            norm.bias.uniform_(-0.5, 0.5)
        x = (torch.randn(3, channels, 9, 7) * 3 + 2).contiguous(memory_format=torch.channels_last)
        assert torch.allclose(group_norm_nhwc(x, norm), norm(x), atol=1e-5)
    x = torch.randn(2, 4, 5, 5)  # not channels-last: the module itself
    norm = torch.nn.GroupNorm(2, 4)
    assert torch.equal(group_norm_nhwc(x, norm), norm(x))


def test_group_norm_nhwc_under_bf16_autocast_keeps_float32_statistics() -> None:
    """Under bf16 autocast (the view-weight network's convolutions then give bf16 maps) the statistics are
    taken in float32 outside autocast (a Gram matrix in bf16 loses the variance of maps whose mean is not
    small against their spread, as here), and PyTorch's own channels-last GroupNorm is several times slower."""
    torch.manual_seed(5)
    norm = torch.nn.GroupNorm(2, 4)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-0.5, 0.5)
    x = (torch.randn(3, 4, 16, 12) + 2.0).contiguous(memory_format=torch.channels_last)
    expected = norm.double()(x.double()).float()
    norm.float()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for inp in (x, x.bfloat16()):
            out = group_norm_nhwc(inp, norm)
            assert out.dtype == inp.dtype and out.is_contiguous(memory_format=torch.channels_last)
            # a bf16 input is compared with the normalisation of that (rounded) input
            ref = norm.double()(inp.double()).float() if inp.dtype == torch.bfloat16 else expected
            norm.float()
            assert torch.allclose(out.float(), ref, atol=0.02 if inp.dtype == torch.bfloat16 else 1e-4)


def test_lstm_pointwise_matches_the_cell_update() -> None:
    torch.manual_seed(5)
    from mvs.model.convlstm import ConvLSTMCell

    cell = ConvLSTMCell(8, 4)
    x = torch.randn(2, 8, 6, 6)
    h0, c0 = torch.randn(2, 4, 6, 6), torch.randn(2, 4, 6, 6)
    with torch.no_grad():
        gates = cell.input_gates(x) + cell.conv_h(h0)
        h_ref, c_ref = cell.step(cell.input_gates(x), (h0, c0))
    h, c = lstm_pointwise(gates, c0, None)
    assert torch.allclose(h, h_ref, atol=1e-6) and torch.allclose(c, c_ref, atol=1e-6)


def _failing_backend(gm, example_inputs):
    raise RuntimeError("no C++ compiler in this test")


def test_compiled_stages_fall_back_to_eager_when_compiling_fails() -> None:
    torch.manual_seed(6)
    model = build_model(NR2Config(block_size=4)).eval()
    ref, src, T, depths = _inputs(B=1, D=6)
    expected = _fast(FastSweep(model), ref, src, T, depths)
    fs = FastSweep(model, compile=True, compile_backend=_failing_backend, compile_lstm=True)
    with pytest.warns(RuntimeWarning, match="torch.compile unavailable"):
        got = _fast(fs, ref, src, T, depths)
    assert torch.allclose(got, expected, atol=ATOL)
    assert not fs.compiled and "no C++ compiler" in fs.compile_error


def test_compiled_stages_trace_and_give_the_same_logits() -> None:
    # The "eager" backend runs the real torch.compile graph capture (dynamo) without generating code,
    # so this checks that both stages trace, without minutes of C++ compilation in the default suite.
    torch.manual_seed(7)
    model = build_model(NR2Config(block_size=4)).eval()
    ref, src, T, depths = _inputs(B=1, D=6)
    expected = _fast(FastSweep(model), ref, src, T, depths)
    fs = FastSweep(model, compile=True, compile_backend="eager", compile_lstm=True)
    got = _fast(fs, ref, src, T, depths)
    assert fs.compiled and fs.compile_error is None
    assert torch.allclose(got, expected, atol=ATOL)


def test_compiled_wrapper_reports_a_failure_at_construction() -> None:
    with pytest.warns(RuntimeWarning):
        wrapped = _Compiled(lambda x: x + 1, backend="no-such-backend")
    assert wrapped.error is not None and wrapped(torch.ones(1)).item() == 2.0


def _camera(tx: float, ty: float = 0.0) -> Camera:
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])
    E = np.eye(4)
    E[0, 3], E[1, 3] = tx, ty
    return Camera(K=K, cam_T_world=E, depth_min=1.0, depth_max=5.0)


def _estimators(model, **kw):
    """The two engines on a random scene; the network's depth alone (smoothing "none": these tests compare
    the engines, and the smoothing's conjugate gradients would turn float rounding into stopping points)."""
    kw.setdefault("smoothing", "none")
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (16, 24, 3), dtype=np.uint8) for _ in range(5)]
    cams = [_camera(tx, ty) for tx, ty in ((0.0, 0.0), (-0.2, 0.1), (0.3, 0.0), (0.1, -0.2), (-0.3, -0.1))]
    out = []
    for engine in ("reference", "fast"):
        est = DepthEstimator(model, InferenceOptions(num_depth=13, num_src=2, precision="fp32", device="cpu",
                                                     engine=engine, **kw))
        for v in range(5):
            est.add_view(v, images[v], cams[v])
        out.append(est)
    return out


@pytest.mark.parametrize("confidence", ["max", "mass"])
def test_estimator_fast_engine_equals_the_reference_engine(confidence: str) -> None:
    torch.manual_seed(8)
    model = build_model(NR2Config(block_size=4)).eval()
    reference, fast = _estimators(model, confidence=confidence)
    assert reference._fast is None and fast._fast is not None
    a, b = reference.estimate(0, [1, 2]), fast.estimate(0, [1, 2])
    assert np.allclose(a.depth, b.depth, rtol=1e-5) and np.allclose(a.confidence, b.confidence, atol=1e-5)


def test_estimate_many_equals_estimate_one_at_a_time() -> None:
    torch.manual_seed(9)
    model = build_model(NR2Config(block_size=4)).eval()
    _, fast = _estimators(model)
    refs, srcs = [0, 3, 4], [[1, 2], [0, 4], [2, 1]]
    together = fast.estimate_many(refs, srcs)
    for r, s, res in zip(refs, srcs, together, strict=True):
        alone = fast.estimate(r, s)
        assert np.allclose(res.depth, alone.depth, rtol=1e-5)
        assert np.allclose(res.confidence, alone.confidence, atol=1e-5)
    assert fast.estimate_many([], []) == []
    with pytest.raises(ConfigError, match="source lists"):
        fast.estimate_many([0, 1], [[2]])
    with pytest.raises(ConfigError, match="at least one source"):
        fast.estimate_many([0], [[]])


def test_views_of_different_sizes_use_the_reference_engine() -> None:
    torch.manual_seed(10)
    model = build_model(NR2Config(block_size=4)).eval()
    reference, fast = _estimators(model)
    small = np.random.default_rng(1).integers(0, 255, (12, 20, 3), dtype=np.uint8)
    K = np.array([[16.0, 0, 9.5], [0, 16.0, 5.5], [0, 0, 1]])
    E = np.eye(4)
    E[0, 3] = 0.25
    for est in (reference, fast):
        est.add_view(5, small, Camera(K=K, cam_T_world=E, depth_min=1.0, depth_max=5.0))
    a, b = reference.estimate(0, [1, 5]), fast.estimate(0, [1, 5])
    assert np.allclose(a.depth, b.depth, rtol=1e-5)


def test_fast_engine_in_bf16_stays_as_close_to_fp32_as_the_reference_engine() -> None:
    # Under autocast the warping coordinates must stay fp32 (a bf16 grid moves samples by a pixel).
    torch.manual_seed(11)
    model = build_model(NR2Config(block_size=4)).eval()
    fp32, _ = _estimators(model)
    results = {}
    for engine in ("reference", "fast"):
        est = DepthEstimator(model, InferenceOptions(num_depth=13, num_src=2, precision="bf16", device="cpu",
                                                     engine=engine))
        assert (est._fast is not None) == (engine == "fast")
        for v in range(5):
            est.add_view(v, fp32._images[v], fp32.camera(v))
        results[engine] = est.estimate(0, [1, 2])
    base = fp32.estimate(0, [1, 2])
    errs = {e: np.median(np.abs(r.depth - base.depth) / base.depth) for e, r in results.items()}
    assert errs["fast"] < 2 * errs["reference"] + 1e-3, errs
    with pytest.raises(ConfigError, match="engine"):
        InferenceOptions(engine="turbo")
