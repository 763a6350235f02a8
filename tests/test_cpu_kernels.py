"""The fused CPU kernels (mvs/model/cpu_kernels.cpp): bit for bit the PyTorch ops they replace (the LSTM
update within 1e-6: its exp is its own), used by the fast sweep when they load, and a working fallback when
they cannot be built."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch
import torch.nn.functional as F

from mvs.model import NR2Config, build_model, cpu_kernels
from mvs.model.fast_sweep import FastSweep, lstm_pointwise

needs_kernels = pytest.mark.skipif(cpu_kernels.load() is None,
                                   reason=f"fused CPU kernels unavailable here: {cpu_kernels.error()}")


def _grid(BN: int, P: int, H: int, W: int, smooth: bool) -> torch.Tensor:
    g = torch.Generator().manual_seed(7)
    if smooth:  # a homography-like warp, partly off the source
        yy, xx = torch.meshgrid(torch.linspace(-1.1, 1.05, H), torch.linspace(-1.05, 1.1, W), indexing="ij")
        base = torch.stack([xx * 0.97 + 0.01 * yy, yy * 1.01], -1)
        grid = torch.cat([base + 0.013 * p for p in range(P)], 0).unsqueeze(0).repeat(BN, 1, 1, 1)
    else:
        grid = torch.rand(BN, P * H, W, 2, generator=g) * 2.6 - 1.3
    grid = grid.contiguous()
    grid[0, :3, :4] = 2.0 * -1e6 / (W - 1) - 1.0  # a point behind the source camera (the sweep's -1e6)
    grid[-1, -1, -1] = float("nan")  # NaN in, NaN out, as grid_sample
    return grid


def _reference_sqdiff(src, grid, ref, N, P):
    """What FastSweep does without the kernels: grid_sample, then (warped - ref) ** 2 into NHWC."""
    BN, C, Hs, Ws = src.shape
    B, _, H, W = ref.shape
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    warped = warped.view(B, N, C, P, H, W)
    out = torch.empty(B, N, P, H, W, C)
    for n in range(N):
        torch.sub(warped[:, n].permute(0, 2, 3, 4, 1), ref.permute(0, 2, 3, 1).unsqueeze(1), out=out[:, n])
    return out.square_()


@needs_kernels
@pytest.mark.parametrize(("C", "smooth"), [(32, True), (32, False), (8, True), (5, False)])
def test_warp_sqdiff_is_grid_sample_minus_reference_squared_to_the_bit(C: int, smooth: bool) -> None:
    B, N, P, H, W, Hs, Ws = 2, 3, 4, 12, 20, 14, 18
    torch.manual_seed(C)
    src = torch.randn(B * N, C, Hs, Ws)
    ref = torch.randn(B, C, H, W)
    grid = _grid(B * N, P, H, W, smooth)
    expected = _reference_sqdiff(src, grid, ref, N, P)
    got = cpu_kernels.warp_sqdiff(src.permute(0, 2, 3, 1).contiguous(), grid,
                                  ref.permute(0, 2, 3, 1).contiguous(), N, P)
    assert got.shape == (B, N, P, H, W, C)
    torch.testing.assert_close(got, expected, rtol=0, atol=0, equal_nan=True)


@needs_kernels
def test_weighted_cost_is_the_negated_weighted_mean_to_the_bit() -> None:
    B, N, P, H, W, C = 2, 4, 3, 6, 10, 32
    torch.manual_seed(3)
    sq = torch.rand(B, N, P, H, W, C)
    weight = torch.rand(B, N, P, H, W)
    w1 = (weight + 1.0).unsqueeze(-1)
    total = sq[:, 0].mul(w1[:, 0])
    for n in range(1, N):
        total.addcmul_(sq[:, n], w1[:, n])
    expected = total.div_(N).neg_()
    assert torch.equal(cpu_kernels.weighted_cost(sq, weight), expected)


@needs_kernels
def test_kernels_refuse_what_they_cannot_take() -> None:
    src, grid, ref = torch.zeros(2, 4, 4, 8), torch.zeros(2, 8, 4, 2), torch.zeros(1, 4, 4, 8)
    with pytest.raises(ValueError, match="N=3"):
        cpu_kernels.warp_sqdiff(src, grid, ref, 3, 2)
    with pytest.raises(ValueError, match="float32 CPU"):
        cpu_kernels.warp_sqdiff(src.double(), grid, ref, 2, 2)


@needs_kernels
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_fast_sweep_with_the_kernels_equals_it_without(precision: str) -> None:
    torch.manual_seed(11)
    model = build_model(NR2Config(block_size=4)).eval()
    B, N, C, H, W, D = 2, 2, model.cfg.feature_channels, 16, 24, 10
    ref = torch.randn(B, C, H, W)
    src = torch.randn(B, N, C, H, W)
    T = torch.eye(4).repeat(B, N, 1, 1)
    T[..., 0, 3] = torch.tensor([[3.0, -2.0], [1.5, 4.0]])
    T[..., 0, 2] = 0.02
    depths = torch.linspace(1.0, 4.0, D).repeat(B, 1)
    runs = {}
    for fused in (True, False):
        fs = FastSweep(model, fused_kernels=fused)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            runs[fused] = torch.stack([logit for _, logit in fs.sweep(ref, src, T, depths)])
    # Warping and cost maps are bit-identical (tests above); the LSTM kernel's sigmoid and tanh are within
    # about 1e-6 of PyTorch's, which stays below 1e-5 in the logits after a whole sweep.
    torch.testing.assert_close(runs[True], runs[False], rtol=0, atol=1e-5 if precision == "fp32" else 2e-2)


def _lstm_inputs(hd: int, H: int, W: int, scale: float, seed: int):
    g = torch.Generator().manual_seed(seed)
    cl = torch.channels_last
    gates = (torch.randn(2, 4 * hd, H, W, generator=g) * scale).contiguous(memory_format=cl)
    c = torch.randn(2, hd, H, W, generator=g).contiguous(memory_format=cl)
    extra = torch.randn(2, hd, H, W, generator=g).contiguous(memory_format=cl)
    return gates, c, extra


@needs_kernels
@pytest.mark.parametrize(("hd", "scale"), [(16, 1.0), (16, 12.0), (8, 4.0), (3, 30.0)])
def test_lstm_update_is_the_pointwise_update_within_1e_6(hd: int, scale: float) -> None:
    gates, c, extra = _lstm_inputs(hd, 7, 9, scale, hd)
    for c_in, e_in in ((None, None), (c, None), (c, extra)):
        h_ref, c_ref = lstm_pointwise(gates, None if c_in is None else c_in.clone(), e_in)
        state = None if c_in is None else c_in.clone()
        h, c_new = cpu_kernels.lstm_update(gates, state, e_in)
        torch.testing.assert_close(h, h_ref, rtol=0, atol=1e-6)
        torch.testing.assert_close(c_new, c_ref, rtol=1e-6, atol=1e-6)
        assert h.is_contiguous(memory_format=torch.channels_last)
        if state is not None:
            assert c_new is state  # updated in place, as the eager update does


@needs_kernels
def test_lstm_update_saturates_and_propagates_nan_like_pytorch() -> None:
    x = torch.tensor([float("nan"), float("inf"), -float("inf"), 1e4, -1e4, 88.5, -88.5, 0.0])
    gates = x.view(1, 1, -1, 1).repeat(1, 4, 1, 1).contiguous(memory_format=torch.channels_last)
    h, c = cpu_kernels.lstm_update(gates, None, None)
    h_ref, c_ref = lstm_pointwise(gates, None, None)
    torch.testing.assert_close(h, h_ref, rtol=0, atol=1e-6, equal_nan=True)
    torch.testing.assert_close(c, c_ref, rtol=0, atol=1e-6, equal_nan=True)
    assert torch.isnan(h.flatten()[0]) and not torch.isnan(h.flatten()[1:]).any()


@needs_kernels
def test_lstm_update_takes_a_state_that_is_not_channels_last() -> None:
    gates, c, extra = _lstm_inputs(4, 5, 6, 3.0, 1)
    state = c.contiguous()  # NCHW: the kernel works on a copy and writes the result back
    h_ref, c_ref = lstm_pointwise(gates, c.clone(), extra)
    h, c_new = cpu_kernels.lstm_update(gates, state, extra)
    assert c_new is state
    torch.testing.assert_close(state, c_ref, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(h, h_ref, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="4 hd"):
        cpu_kernels.lstm_update(gates[:, :7], None, None)


def _run(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=600)


def test_turned_off_the_sweep_uses_the_pytorch_ops_and_says_why() -> None:
    proc = _run(
        """
        import torch
        from mvs.model import cpu_kernels
        from mvs.model import NR2Config, build_model
        from mvs.model.fast_sweep import FastSweep, lstm_pointwise
        assert cpu_kernels.load() is None and "NR2_CPU_KERNELS=0" in cpu_kernels.error()
        model = build_model(NR2Config(block_size=4)).eval()
        C = model.cfg.feature_channels
        ref, src, T = torch.randn(1, C, 8, 8), torch.randn(1, 1, C, 8, 8), torch.eye(4).view(1, 1, 4, 4)
        with torch.inference_mode():
            logits = [l for _, l in FastSweep(model).sweep(ref, src, T, torch.linspace(1, 2, 4).view(1, 4))]
        assert len(logits) == 4
        try:
            list(FastSweep(model, fused_kernels=True).sweep(ref, src, T, torch.linspace(1, 2, 4).view(1, 4)))
        except RuntimeError as exc:
            assert "required but unavailable" in str(exc) and "NR2_CPU_KERNELS=0" in str(exc), exc
        else:
            raise AssertionError("fused_kernels=True must fail when they are off")
        print("ok")
        """,
        {"NR2_CPU_KERNELS": "0", "PYTHONPATH": _pythonpath()},
    )
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]


def test_a_failing_compiler_warns_and_leaves_nothing_in_the_cache(tmp_path) -> None:
    proc = _run(
        """
        import warnings
        from mvs.model import cpu_kernels
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert cpu_kernels.load() is None
        assert any("fused CPU kernels unavailable" in str(w.message) for w in caught), caught
        print("error:", cpu_kernels.error())
        """,
        {"NR2_KERNEL_CACHE": str(tmp_path / "cache"), "CXX": str(tmp_path / "no-such-compiler"),
         "PYTHONPATH": _pythonpath()},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "error:" in proc.stdout
    # The private build folder is gone and no partial extension or lock is left for the next process.
    leftovers = list((tmp_path / "cache").rglob("*")) if (tmp_path / "cache").exists() else []
    assert leftovers == [], leftovers


@needs_kernels
def test_the_cache_holds_one_whole_extension_and_is_reused(tmp_path) -> None:
    code = """
        from mvs.model import cpu_kernels
        assert cpu_kernels.load() is not None, cpu_kernels.error()
        print(cpu_kernels.module_name())
        """
    env = {"NR2_KERNEL_CACHE": str(cpu_kernels.cache_dir()), "PYTHONPATH": _pythonpath()}
    first = _run(code, env)
    assert first.returncode == 0, first.stderr[-3000:]
    name = first.stdout.split()[-1]
    assert (cpu_kernels.cache_dir() / f"{name}.so").is_file()
    assert not [p for p in cpu_kernels.cache_dir().iterdir() if p.name.startswith(name) and p.suffix != ".so"]


def _pythonpath() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    return os.pathsep.join([os.path.dirname(here), here, os.environ.get("PYTHONPATH", "")])


@needs_kernels
def test_view_weight_tail_is_the_network_after_its_first_convolution() -> None:
    torch.manual_seed(5)
    model = build_model(NR2Config()).eval()
    vw = model.view_weight
    with torch.no_grad():  # trained-like affine maps and a bias, not the initial ones
        for n in (vw.norm_in, vw.res_norm1, vw.res_norm2):
            n.weight.uniform_(0.5, 1.5)
            n.bias.uniform_(-0.3, 0.3)
        vw.conv_out.bias.fill_(0.2)
    sq = (torch.rand(6, model.cfg.feature_channels, 13, 17) * 3).contiguous(memory_format=torch.channels_last)
    fs = FastSweep(model, fused_kernels=False)
    with torch.no_grad():
        expected = fs._view_weight(sq)
        exact = vw.double()(sq.double())
        vw.float()
        got = cpu_kernels.view_weight_tail(vw.conv_in(sq), cpu_kernels.ViewWeightTail.of(vw))
    assert got.shape == expected.shape == (6, 1, 13, 17)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-5)
    assert (got.double() - exact).abs().max() <= (expected.double() - exact).abs().max() + 1e-6
    vw.res_norm1.eps = 1e-3
    with pytest.raises(ValueError, match="GroupNorms"):
        cpu_kernels.ViewWeightTail.of(vw)


@needs_kernels
def test_fast_sweep_packs_the_view_weight_tail_once_and_on_refresh() -> None:
    torch.manual_seed(6)
    model = build_model(NR2Config()).eval()
    vw = model.view_weight
    sq = (torch.rand(4, model.cfg.feature_channels, 9, 11) * 3).contiguous(memory_format=torch.channels_last)
    fs = FastSweep(model)
    with torch.no_grad():
        before = fs._view_weight(sq, fused=True)
        vw.conv_out.bias.fill_(0.7)  # a new bias is seen only after refresh (the pack is a copy)
        torch.testing.assert_close(fs._view_weight(sq, fused=True), before, rtol=0, atol=0)
        fs.refresh()
        after = fs._view_weight(sq, fused=True)
        torch.testing.assert_close(after, FastSweep(model, fused_kernels=False)._view_weight(sq), rtol=0, atol=1e-5)
        assert not torch.allclose(after, before)
        vw.res_norm2.eps = 1e-3  # GroupNorms the kernel cannot take: the sweep falls back to the ops
        fs.refresh()
        assert fs._vw_tail is None
        torch.testing.assert_close(fs._view_weight(sq, fused=True), fs._view_weight(sq), rtol=0, atol=0)
