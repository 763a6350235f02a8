"""The inference form of the depth sweep: the same network as :meth:`NR2Net.sweep`, arranged for speed.

:meth:`NR2Net.sweep` is the reference (and the training path); :class:`FastSweep` computes the same
logits without gradients, with these changes, none of which alters the maths:

- several reference views go through one sweep as a batch (the recurrence is sequential over planes,
  not over references);
- all source views of a block are warped by one ``grid_sample`` call (sources folded into the batch),
  and the view-weight network runs once over all sources and planes of the block;
- tensors are channels-last (NHWC in memory), which the CPU convolution kernels prefer for the small
  channel counts of the cells, and which makes the warped features of a block a (B N Db, C, H, W) batch
  without a copy;
- the gate convolutions of each ConvLSTM cell over ``x`` and ``h`` are one convolution over ``[x, h]``
  (the weights are concatenated once, at construction, from the stored parameters); the first cell's
  input gates and attention-gate input are one convolution batched over the planes of a block;
- the attention gate's block-state term ``W_a,B * B(t-1)`` is computed once per block instead of once
  per plane (B(t-1) only changes at block ends);
- the pointwise LSTM updates run in place on preallocated state buffers;
- on CPU, when they can be compiled, the fused kernels of :mod:`mvs.model.cpu_kernels` run: warping +
  subtraction of the reference + squaring, and the view-weighted sum over the sources (one pass each over
  the block's squared differences instead of several; bit-identical to the PyTorch ops they replace);
  each cell's LSTM update (one pass over the gates instead of seven over channel slices; its own
  vectorised exp puts sigmoid and tanh within about 1e-6 of PyTorch's); the view-weight network after its
  first convolution (GroupNorms, 1x1 convolutions, sigmoid: four passes over 4 channels instead of a dozen
  ops over full tensors; within about 1e-5).

Its arithmetic follows the network's one policy (:mod:`mvs.model.precision`): the same parts in float32.

The state_dict of the network is untouched: the fused weights are derived tensors, rebuilt by
:meth:`FastSweep.refresh` (call it after loading new weights into the same model).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import nn

import mvs.model.precision as precision
from mvs.check import check_shapes
from mvs.geometry import normalise_uv, pixel_grid
from mvs.model import cpu_kernels
from mvs.model.convlstm import ConvLSTMCell
from mvs.model.nr2net import NR2Net
from mvs.model.precision import fp32, like

Sections = Callable[[str], contextlib.AbstractContextManager]
"""A profiling hook: ``sections(name)`` is entered around each named stage of a plane or block."""

SECTION_NAMES = (
    "warping",
    "cost map + view weights",
    "cell 0 input gates (per block)",
    "cell 0",
    "cell 1",
    "cell 2",
    "cell 3",
    "cell 4",
    "U-Net glue (pool, upsample, head)",
    "depth attention",
)


def _no_sections(name: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext()


def _cl(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)


class _FusedCell:
    """One ConvLSTM cell with its ``[x, h]`` gate convolution as one weight (derived, not a parameter)."""

    def __init__(self, cell: ConvLSTMCell) -> None:
        self.cell = cell
        self.hidden = cell.hidden
        self.pad = cell.conv_x.padding
        self.refresh()

    def refresh(self) -> None:
        cell = self.cell
        with torch.no_grad():
            self.w_xh = _cl(torch.cat([cell.conv_x.weight, cell.conv_h.weight], dim=1).detach().clone())
            self.w_x = _cl(cell.conv_x.weight.detach().clone())
            self.b_x = cell.conv_x.bias.detach().clone()
            self.w_h = _cl(cell.conv_h.weight.detach().clone())
            if cell.non_local:
                self.w_in = _cl(torch.cat([cell.conv_x.weight, cell.conv_a_x.weight], dim=0).detach().clone())
                self.b_in = torch.cat([cell.conv_x.bias, cell.conv_a_x.bias]).detach().clone()
                self.w_ab = _cl(cell.conv_a_block.weight.detach().clone())
            else:
                self.w_in, self.b_in = self.w_x, self.b_x

    def input_gates(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C_in, H, W) -> (N, G, H, W): the state-independent gates (x part, biases, attention x part)."""
        return F.conv2d(x, self.w_in, self.b_in, padding=self.pad)

    def gates(self, x: torch.Tensor, h: torch.Tensor | None) -> torch.Tensor:
        """(B, 4 hidden, H, W) pre-activations from the input and the previous hidden state (None = zero)."""
        if h is None:
            return F.conv2d(x, self.w_x, self.b_x, padding=self.pad)
        return F.conv2d(torch.cat([x, h], dim=1), self.w_xh, self.b_x, padding=self.pad)


def lstm_pointwise(
    gates: torch.Tensor, c: torch.Tensor | None, extra: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The LSTM update as a pure function (the form ``torch.compile`` fuses into one loop).

    Args:
        gates: (B, 4 hd, H, W) pre-activations i, f, o, g. c: (B, hd, H, W) previous cell state or None.
        extra: (B, hd, H, W) added to the cell state (the non-local term) or None.

    Returns:
        (h, c), each (B, hd, H, W) float32.
    """
    hd = gates.shape[1] // 4
    gates = fp32(gates)
    i, f = torch.sigmoid(gates[:, :hd]), torch.sigmoid(gates[:, hd : 2 * hd])
    o, g = torch.sigmoid(gates[:, 2 * hd : 3 * hd]), torch.tanh(gates[:, 3 * hd :])
    c = i * g if c is None else f * c + i * g
    if extra is not None:
        c = c + extra
    return o * torch.tanh(c), c


class _Compiled:
    """A function run through ``torch.compile``, falling back to the eager function for good on any failure.

    ``torch.compile`` needs a working C++ compiler on the CPU and can fail when the graph is first
    traced or compiled, i.e. at the first call; the fallback then warns once and keeps the result
    correct. ``error`` holds the reason, ``None`` while compiling works.
    """

    def __init__(self, fn: Callable, backend: str | Callable = "inductor") -> None:
        self.fn = fn
        self.error: str | None = None
        try:
            self.compiled = torch.compile(fn, backend=backend, dynamic=False)
        except Exception as exc:  # noqa: BLE001 - any failure means: run eagerly
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        self.compiled = None
        warnings.warn(f"torch.compile unavailable, running eagerly ({self.error[:200]})", RuntimeWarning,
                      stacklevel=3)

    def __call__(self, *args):
        if self.compiled is not None:
            try:
                return self.compiled(*args)
            except Exception as exc:  # noqa: BLE001
                self._fail(exc)
        return self.fn(*args)


def _kernel_lstm(
    gates: torch.Tensor, c: torch.Tensor | None, extra: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`lstm_pointwise` through the fused CPU kernel (float32 gates: bf16 ones are cast first).

    Args:
        gates: (B, 4 hd, H, W) pre-activations. c: (B, hd, H, W) float32 cell state (updated in place) or
            None. extra: (B, hd, H, W) float32 non-local term or None.

    Returns:
        (h, c), each (B, hd, H, W) float32 channels-last.
    """
    return cpu_kernels.lstm_update(fp32(gates), c, extra)


class _CellState:
    """(h, c) of one cell, updated in place plane after plane. c in float32 (like :class:`ConvLSTMCell`)."""

    def __init__(self) -> None:
        self.h: torch.Tensor | None = None
        self.c: torch.Tensor | None = None

    def update(self, gates: torch.Tensor, extra: torch.Tensor | None = None, fused: Callable | None = None):
        """Apply the LSTM update to the (B, 4 hd, H, W) pre-activations, in place; returns the new h.

        ``extra`` is added to the cell state (the non-local term A(d) * B(t-1)). ``fused``: a compiled
        :func:`lstm_pointwise` to use instead of the in-place eager update.
        """
        if fused is not None:
            self.h, self.c = fused(gates, self.c, extra)
            return self.h
        hd = gates.shape[1] // 4
        gates = fp32(gates)
        gates[:, : 3 * hd].sigmoid_()
        gates[:, 3 * hd :].tanh_()
        i, f, o, g = gates[:, :hd], gates[:, hd : 2 * hd], gates[:, 2 * hd : 3 * hd], gates[:, 3 * hd :]
        if self.c is None:
            self.c = _cl(i * g)
        else:
            self.c.mul_(f).addcmul_(i, g)
        if extra is not None:
            self.c.add_(extra)
        h = torch.tanh(self.c).mul_(o)
        self.h = h
        return h


class FastSweep:
    """Inference-only sweep of an :class:`NR2Net` (see the module docstring).

    Args:
        model: the network (in eval mode; its weights are read, never changed).
        channels_last: NHWC memory format for the recurrent part (False: the default NCHW; same maths).
        compile: run the warping + cost maps and the LSTM pointwise updates through ``torch.compile``
            (fused loops; compiling takes minutes on a small CPU, once per image size), falling back to
            eager execution with a warning when it fails (see :attr:`compile_error`).
        compile_backend: the ``torch.compile`` backend (tests pass a failing one to check the fallback).
        compile_lstm: with ``compile``, also compile the pointwise LSTM updates (:func:`lstm_pointwise`).
        chunk_bytes: the most memory the warped source features of one chunk of planes may take; a block
            of s planes is warped in chunks of planes that fit (peak memory then stays bounded for
            large images and many sources; it never depends on D).
        fused_kernels: on CPU tensors, warp + squared differences and the view-weighted sum run as the
            fused kernels of :mod:`mvs.model.cpu_kernels` (one pass each instead of several; the same
            arithmetic), and so do each cell's LSTM update (its sigmoid and tanh within about 1e-6 of
            PyTorch's) and the view-weight network after its first convolution (within about 1e-5).
            None: when they load (a compiler is there), else the PyTorch ops; True: required (an error
            names why they are unavailable); False: never.
    """

    def __init__(
        self,
        model: NR2Net,
        channels_last: bool = True,
        chunk_bytes: int = 512 * 2**20,
        compile: bool = False,
        compile_backend: str | Callable = "inductor",
        compile_lstm: bool = False,
        fused_kernels: bool | None = None,
    ) -> None:
        if chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be positive, got {chunk_bytes}")
        self.model = model
        self.chunk_bytes = chunk_bytes
        self.cfg = model.cfg
        self.channels_last = channels_last
        self.fused_kernels = fused_kernels
        self.cells = [_FusedCell(c) for c in model.regularizer.cells]
        self.refresh()
        self._warp_cost = _Compiled(self._warp_cost_eager, compile_backend) if compile else None
        # The LSTM updates stay eager unless asked for: compiled per cell shape they hit dynamo's
        # recompile limit and were measured slower (docs/benchmarks.md).
        self._lstm = _Compiled(lstm_pointwise, compile_backend) if compile and compile_lstm else None

    @property
    def compiled(self) -> bool:
        """True while the compiled stages are in use (False: eager, by choice or after a fallback)."""
        parts = [p for p in (self._warp_cost, self._lstm) if p is not None]
        return bool(parts) and all(p.error is None for p in parts)

    @property
    def compile_error(self) -> str | None:
        """Why compiling failed (None when it works or was not asked for)."""
        return next((p.error for p in (self._warp_cost, self._lstm) if p is not None and p.error), None)

    def _warp_cost_eager(self, ref_feat, src_feats, src_P_ref, depths, H: int, W: int) -> torch.Tensor:
        B, N = src_feats.shape[:2]
        return self.cost(ref_feat, self.warp(src_feats, src_P_ref, depths, (H, W)), B, N)

    def refresh(self) -> None:
        """Rebuild the fused weights from the model's current parameters."""
        for c in self.cells:
            c.refresh()
        vw = self.model.view_weight
        self._vw_tail = None  # the fused kernel's packed view-weight parameters, where its shapes allow it
        if vw.conv_in.out_channels in (4, 8):
            try:
                self._vw_tail = cpu_kernels.ViewWeightTail.of(vw)
            except ValueError:
                pass  # GroupNorms the kernel does not handle: the PyTorch ops run instead
        att = self.model.attention
        if att is not None:
            # The gate convolution reads the raw maps flattened c-major ((c, s) -> c * S + s); here they
            # are concatenated plane after plane (s * C + c), so its input channels are permuted to match.
            w = att.gates.weight.detach()
            C, S = att.raw_channels, att.samples
            head = w[:, : C * S].reshape(w.shape[0], C, S, *w.shape[2:]).transpose(1, 2).reshape(w.shape[0], C * S,
                                                                                                   *w.shape[2:])
            self.att_gate_w = self._fmt(torch.cat([head, w[:, C * S :]], dim=1).clone())

    @property
    def _memory(self) -> torch.memory_format:
        """The memory format of new buffers (allocated in it: converting an empty tensor is a full copy)."""
        return torch.channels_last if self.channels_last else torch.contiguous_format

    def _fmt(self, x: torch.Tensor) -> torch.Tensor:
        return _cl(x) if self.channels_last else x.contiguous()

    def warp(self, src_feats: torch.Tensor, src_P_ref: torch.Tensor, depths: torch.Tensor, size: tuple[int, int]):
        """All sources of all references warped to a block of planes in one sampling call.

        Args:
            src_feats: (B, N, C, Hs, Ws) source features.
            src_P_ref: (B, N, 4, 4) reference -> source transforms.
            depths: (B, Db) the block's plane depths.
            size: (H, W) of the references.

        Returns:
            (B, N, C, Db, H, W) warped features (NCHW memory); zero outside the sources.
        """
        sizes = check_shapes([(src_feats, "B N C Hs Ws", "src_feats"), (src_P_ref, "B N 4 4", "src_P_ref"),
                              (depths, "B Db", "depths")])
        B, N, C, Db = sizes["B"], sizes["N"], sizes["C"], sizes["Db"]
        H, W = size
        with precision.geometry_region(src_feats.device.type):  # coordinates need fp32
            return self._warp_fp32(src_feats, src_P_ref, depths, B, N, C, Db, H, W)

    def _warp_fp32(self, src_feats, src_P_ref, depths, B: int, N: int, C: int, Db: int, H: int, W: int):
        grid_n = self._sample_grid(src_feats, src_P_ref, depths, B, N, Db, H, W)
        flat = fp32(src_feats).reshape(B * N, C, *src_feats.shape[-2:]).contiguous()
        # NCHW sampling (measured: faster than from NHWC features, which is also slower on smooth grids).
        warped = F.grid_sample(flat, grid_n, mode="bilinear", padding_mode="zeros", align_corners=True)
        return warped.view(B, N, C, Db, H, W)

    def _sample_grid(self, src_feats, src_P_ref, depths, B: int, N: int, Db: int, H: int, W: int) -> torch.Tensor:
        """(B N, Db H, W, 2) ``grid_sample`` coordinates (align_corners=True) of every reference pixel on each
        plane in each source; a point behind a source camera gets coordinates far outside (zero)."""
        T = fp32(src_P_ref).reshape(B * N, 4, 4)
        grid = pixel_grid(H, W, src_feats.device, T.dtype)  # (3, HW)
        rot = T[:, :3, :3] @ grid  # (BN, 3, HW)
        d = fp32(depths).repeat_interleave(N, dim=0).view(B * N, 1, Db, 1)
        xyz = rot.unsqueeze(2) * d + T[:, :3, 3].view(B * N, 3, 1, 1)  # (BN, 3, Db, HW)
        z = xyz[:, 2:3]
        valid = z > 1e-6
        uv = torch.where(valid, xyz[:, :2] / z.clamp(min=1e-6), torch.full_like(xyz[:, :2], -1e6))
        uv = uv.permute(0, 2, 3, 1).reshape(B * N, Db * H, W, 2)
        return normalise_uv(uv, src_feats.shape[-2], src_feats.shape[-1])

    def _use_fused(self, x: torch.Tensor) -> bool:
        """Whether this sweep runs the fused CPU kernels (see ``fused_kernels``)."""
        if self.fused_kernels is False or self._warp_cost is not None or not self.channels_last:
            return False
        if x.device.type != "cpu":
            return False
        if cpu_kernels.load() is None:
            if self.fused_kernels:
                raise RuntimeError(f"fused CPU kernels required but unavailable: {cpu_kernels.error()}")
            return False
        return True

    def _fused_warp_cost(self, src_nhwc, ref_nhwc, src_feats, src_P_ref, planes, B, N, H, W, sections):
        """:meth:`warp` + :meth:`cost` of a chunk of planes through the fused kernels: (B p, C, H, W)
        channels-last negated cost maps (warping and the weighted sum equal to the PyTorch ops' to the bit,
        the view weights within about 1e-5: :func:`cpu_kernels.view_weight_tail`)."""
        p, C = planes.shape[1], src_nhwc.shape[-1]
        with sections("warping"):  # with the kernels, this also subtracts the reference and squares
            with precision.geometry_region(src_feats.device.type):
                grid_n = self._sample_grid(src_feats, src_P_ref, planes, B, N, p, H, W)
                sq6 = cpu_kernels.warp_sqdiff(src_nhwc, grid_n, ref_nhwc, N, p)  # (B, N, p, H, W, C)
            del grid_n
        with sections("cost map + view weights"):
            sq = sq6.view(B * N * p, H, W, C).permute(0, 3, 1, 2)  # channels-last (B N p, C, H, W)
            weight = fp32(self._view_weight(sq, fused=True)).reshape(B, N, p, H, W)
            total = cpu_kernels.weighted_cost(sq6, weight)  # (B, p, H, W, C)
            return total.view(B * p, H, W, C).permute(0, 3, 1, 2)

    def cost(self, ref_feat: torch.Tensor, warped: torch.Tensor, B: int, N: int) -> torch.Tensor:
        """Negated view-weighted cost maps -C(d) of a block, (B Db, C, H, W), from (B, N, C, Db, H, W) warped
        features (negated as in :meth:`NR2Net.sweep`: the regulariser reads -C(d), higher = better match)."""
        Db = warped.shape[3]
        C, H, W = warped.shape[2], warped.shape[4], warped.shape[5]
        # (B, 1, C, H, W), NCHW like the warped features: with two of the subtraction's three operands
        # row-major it walks along rows, not along channels strided by a whole block (measured 5x slower)
        ref = fp32(ref_feat).contiguous().unsqueeze(1)
        # The squared differences go straight into the (B, N, Db) batch layout of the view-weight network
        # (channels-last when enabled): the subtraction does the layout change in the same pass. They stay
        # float32 under autocast too (measured: writing them as bf16 costs more in conversion than it saves).
        sq = torch.empty(B * N * Db, C, H, W, device=warped.device, dtype=precision.STATE_DTYPE,
                         memory_format=self._memory)
        sq6 = sq.view(B, N, Db, C, H, W) if not self.channels_last else _as6(sq, B, N, Db)
        for n in range(N):
            torch.sub(warped[:, n].transpose(1, 2), ref, out=sq6[:, n])
        sq.square_()
        # (B N Db, 1, H, W); float32 for the weighted sum (mixed-dtype broadcasts take a slow path on CPU)
        weight = fp32(self._view_weight(sq))
        weight = (weight.view(B, N, Db, 1, H, W) if not self.channels_last else _as6(weight, B, N, Db)).add_(1.0)
        total = sq6[:, 0].mul(weight[:, 0])
        for n in range(1, N):
            total.addcmul_(sq6[:, n], weight[:, n])
        total = total.div_(N).neg_()  # (B, Db, C, H, W)
        return total.view(B * Db, C, H, W) if not self.channels_last else _as4(total)

    def _view_weight(self, sq: torch.Tensor, fused: bool = False) -> torch.Tensor:
        """:class:`ViewWeightNet` with its GroupNorms as :func:`group_norm_nhwc` in channels-last; ``fused``:
        everything after its first convolution as the CPU kernel :func:`cpu_kernels.view_weight_tail`."""
        vw = self.model.view_weight
        gn = group_norm_nhwc if self.channels_last else _gn
        with precision.cost_region(sq.device.type):
            if fused and self._vw_tail is not None:
                return cpu_kernels.view_weight_tail(fp32(vw.conv_in(sq)), self._vw_tail)
            x = torch.relu_(gn(vw.conv_in(sq), vw.norm_in))
            y = torch.relu_(gn(vw.res1(x), vw.res_norm1))
            x = torch.relu_(x.add_(gn(vw.res2(y), vw.res_norm2)))
            return torch.sigmoid_(vw.conv_out(x))

    def sweep(
        self,
        ref_feat: torch.Tensor,
        src_feats: torch.Tensor,
        src_P_ref: torch.Tensor,
        depths: torch.Tensor,
        sections: Sections = _no_sections,
    ) -> Iterator[tuple[int, torch.Tensor]]:
        """The logits of every plane, in sweep order, for a batch of reference views.

        Args:
            ref_feat: (B, C, H, W) reference features; H and W divisible by 4.
            src_feats: (B, N, C, Hs, Ws) source features (N sources per reference).
            src_P_ref: (B, N, 4, 4) reference -> source transforms.
            depths: (B, D) plane depths in sweep order.
            sections: optional profiling hook (see :data:`Sections`).

        Yields:
            (k, logit) with logit (B, H, W) float32, equal to :meth:`NR2Net.sweep`'s within rounding.
        """
        sizes = check_shapes([(ref_feat, "B C H W", "ref_feat"), (src_feats, "B N C Hs Ws", "src_feats"),
                              (src_P_ref, "B N 4 4", "src_P_ref"), (depths, "B D", "depths")])
        B, N, C, H, W, D = (sizes[k] for k in "BNCHWD")
        if H % 4 or W % 4:
            raise ValueError(f"reference size {W}x{H} must be divisible by 4 for the U-Net")
        model = self.model
        reg = model.regularizer
        att = model.attention
        nl = reg.non_local_cell
        s = self.cfg.block_size
        ref_feat = self._fmt(fp32(ref_feat))
        fused = self._use_fused(ref_feat)
        lstm = self._lstm if self._lstm is not None else (_kernel_lstm if fused else None)
        if fused:  # NHWC copies for the kernels, once per sweep
            ref_nhwc = ref_feat.permute(0, 2, 3, 1).contiguous()
            src_nhwc = fp32(src_feats).permute(0, 1, 3, 4, 2).reshape(B * N, *src_feats.shape[-2:], C).contiguous()
        states = [_CellState() for _ in reg.cells]
        block_state: torch.Tensor | None = None
        for start in range(0, D, s):
            block = depths[:, start : start + s]
            Db = block.shape[1]
            # Warp and cost maps in chunks of planes whose warped features fit in ``chunk_bytes``,
            # written into one (B, Db, C, H, W) buffer of the block (per-plane work: chunking is exact).
            chunk = max(1, min(Db, self.chunk_bytes // max(1, B * N * C * H * W * 4)))
            x = None
            for c0 in range(0, Db, chunk):
                planes = block[:, c0 : c0 + chunk]
                if fused:
                    part = self._fused_warp_cost(src_nhwc, ref_nhwc, src_feats, src_P_ref, planes, B, N, H, W,
                                                 sections)
                elif self._warp_cost is not None:
                    with sections("warping + cost map (compiled)"):
                        part = self._fmt(self._warp_cost(ref_feat, src_feats, src_P_ref, planes, H, W))
                else:
                    with sections("warping"):
                        warped = self.warp(src_feats, src_P_ref, planes, (H, W))
                    with sections("cost map + view weights"):
                        part = self.cost(ref_feat, warped, B, N)  # (B p, C, H, W)
                        del warped
                with sections("cost map + view weights"):
                    if chunk >= Db:
                        x = part
                    else:
                        if x is None:
                            x = torch.empty(B * Db, C, H, W, dtype=part.dtype, device=part.device,
                                            memory_format=self._memory)
                        p = part.shape[0] // B
                        xs = x.view(B, Db, C, H, W) if not self.channels_last else _as5(x, B, Db)
                        ps = part.view(B, p, C, H, W) if not self.channels_last else _as5(part, B, p)
                        xs[:, c0 : c0 + p].copy_(ps)
            with sections("cell 0 input gates (per block)"):
                x0 = self.cells[0].input_gates(x)
                G = x0.shape[1]
                x0 = x0.view(B, Db, G, H, W) if not self.channels_last else _as5(x0, B, Db)
                a_block = None
                if block_state is not None and self.cells[nl].cell.non_local:
                    fc = self.cells[nl]
                    a_block = F.conv2d(self._fmt(like(block_state, x0)), fc.w_ab, padding=fc.pad)
            regs = []
            for p in range(Db):
                logit, h_last = self._step(x0[:, p], states, block_state, a_block, sections, lstm)
                if p % 2 == 0:
                    regs.append(h_last)
                yield start + p, logit
            if att is not None:
                with sections("depth attention"):
                    xs = x.view(B, Db, C, H, W) if not self.channels_last else _as5(x, B, Db)
                    block_state = self._attention([xs[:, q] for q in range(0, Db, 2)], regs, block_state)

    def _attention(self, raw: list[torch.Tensor], regs: list[torch.Tensor], block_state: torch.Tensor | None):
        """:class:`DepthAttention` on per-plane maps, without stacking them into a 5-D volume.

        Args:
            raw: the block's every other raw cost map, each (B, C_raw, H, W); fewer than s/2 in a last,
                partial block (the absent planes are zero, as in :meth:`NR2Net.sweep`).
            regs: the regularised features of the same planes, each (B, C_reg, H, W).
            block_state: B(t-1) (B, C_B, H/scale, W/scale) or None (zero).

        Returns:
            B(t), (B, C_B, H/scale, W/scale) float32.
        """
        att = self.model.attention
        S = att.samples
        if att.scale > 1:
            raw = [F.avg_pool2d(r, att.scale) for r in raw]
            regs = [F.avg_pool2d(r, att.scale) for r in regs]
        missing = S - len(raw)
        if missing > 0:
            raw = raw + [torch.zeros_like(raw[0])] * missing
            regs = regs + [torch.zeros_like(regs[0])] * missing
        max_raw, max_reg = raw[0].clone(), regs[0].clone()
        sum_raw, sum_reg = raw[0].clone(), regs[0].clone()
        for r, g in zip(raw[1:], regs[1:], strict=True):
            torch.maximum(max_raw, r, out=max_raw)
            torch.maximum(max_reg, g, out=max_reg)
            sum_raw.add_(r)
            sum_reg.add_(g)
        pooled = torch.cat([max_raw, like(max_reg, max_raw), sum_raw.div_(S), like(sum_reg.div_(S), max_raw)], 1)
        feat = att.att_res(att.att_conv(self._fmt(pooled)))
        if block_state is None:
            block_state = torch.zeros_like(feat)
        state = self._fmt(like(block_state, raw[0]))
        g = F.conv2d(torch.cat([*raw, state], dim=1), self.att_gate_w, att.gates.bias, padding=att.gates.padding)
        g_i, g_f = torch.sigmoid(fp32(g)).chunk(2, dim=1)
        return g_i * torch.tanh(fp32(feat)) + g_f * fp32(block_state)

    def _step(self, x0g, states, block_state, a_block, sections, lstm):
        """One plane through the five cells; returns (logit (B, H, W), last hidden state). ``lstm``: the
        pointwise LSTM update to use (see :meth:`_CellState.update`), None for the eager one."""
        reg = self.model.regularizer
        cells = self.cells
        nl = reg.non_local_cell

        def extra(k: int, gates_in: torch.Tensor | None, x_in: torch.Tensor | None) -> torch.Tensor | None:
            """A(d) * B(t-1) for the non-local cell k (None elsewhere or for the first block)."""
            if k != nl or block_state is None or a_block is None:
                return None
            if gates_in is None:  # cells other than the first: the attention x part per plane
                fc = cells[k]
                gates_in = F.conv2d(x_in, _cl(fc.cell.conv_a_x.weight), fc.cell.conv_a_x.bias, padding=fc.pad)
            a = torch.sigmoid(fp32(gates_in + a_block))
            return a.mul_(fp32(block_state))

        hd0 = cells[0].hidden
        with sections("cell 0"):
            st = states[0]
            g = x0g[:, : 4 * hd0]
            if st.h is not None:
                g = F.conv2d(st.h, cells[0].w_h, padding=cells[0].pad).add_(g)
            else:
                g = g.clone()
            e = extra(0, x0g[:, 4 * hd0 :], None) if cells[0].cell.non_local else None
            h0 = st.update(g, e, lstm)
        outs = [h0]
        with sections("U-Net glue (pool, upsample, head)"):
            x1 = F.max_pool2d(h0, 2)
        for k in (1, 2, 3, 4):
            if k == 2:
                with sections("U-Net glue (pool, upsample, head)"):
                    x_in = F.max_pool2d(outs[1], 2)
            elif k == 3:
                with sections("U-Net glue (pool, upsample, head)"):
                    x_in = torch.cat([reg.up1(outs[2]), outs[1]], dim=1)
            elif k == 4:
                with sections("U-Net glue (pool, upsample, head)"):
                    x_in = torch.cat([reg.up2(outs[3]), outs[0]], dim=1)
            else:
                x_in = x1
            with sections(f"cell {k}"):
                st = states[k]
                g = cells[k].gates(x_in, st.h)
                e = extra(k, None, x_in) if cells[k].cell.non_local else None
                outs.append(st.update(g, e, lstm))
        with sections("U-Net glue (pool, upsample, head)"):
            logit = reg.head(outs[4])
        return fp32(logit[:, 0]), outs[4]


def _gn(x: torch.Tensor, norm: nn.GroupNorm) -> torch.Tensor:
    return norm(x)


def group_norm_nhwc(x: torch.Tensor, norm: nn.GroupNorm) -> torch.Tensor:
    """GroupNorm of a channels-last (N, C, H, W) tensor as reductions over a view (same maths as ``norm(x)``).

    PyTorch's channels-last GroupNorm kernel is several times slower than NCHW for few channels (4 in
    the view-weight network); here the per-channel sums come from one reduction over the (N, H W, C)
    view of the NHWC memory and the sums of squares from the diagonal of a C x C Gram matrix (one
    batched matmul), combined per group in float64, and the affine map is applied in one pass.
    """
    N, C, H, W = x.shape
    G = norm.num_groups
    if not x.is_contiguous(memory_format=torch.channels_last) or C > 16:
        return norm(x)
    if x.dtype != torch.float32 or torch.is_autocast_enabled(x.device.type):
        # Reduced precision: the statistics and the map in float32, outside autocast (which would run the
        # Gram matrix in bf16, losing the variance's precision, behind two extra casts).
        with torch.autocast(x.device.type, enabled=False):
            out = group_norm_nhwc(x.float().contiguous(memory_format=torch.channels_last), norm)
        return out.to(x.dtype)
    view = x.permute(0, 2, 3, 1).reshape(N, H * W, C)
    s1 = view.sum(1).double().view(N, G, C // G).sum(2)  # (N, G)
    s2 = torch.bmm(view.transpose(1, 2), view).diagonal(dim1=1, dim2=2).double().view(N, G, C // G).sum(2)
    count = H * W * (C // G)
    mean = s1 / count
    var = (s2 / count - mean * mean).clamp(min=0.0)
    rstd = torch.rsqrt(var + norm.eps)
    scale = rstd.repeat_interleave(C // G, dim=1)
    shift = -mean.repeat_interleave(C // G, dim=1) * scale
    if norm.affine:
        scale = scale * norm.weight.double()
        shift = shift * norm.weight.double() + norm.bias.double()
    return torch.addcmul(shift.float().view(N, C, 1, 1), x, scale.float().view(N, C, 1, 1))


def _as4(x: torch.Tensor) -> torch.Tensor:
    """A channels-last (B, N, Db, C, H, W) view (memory b n p h w c) as (B N Db, C, H, W) channels-last."""
    C, H, W = x.shape[-3:]
    return x.permute(*range(x.dim() - 3), -2, -1, -3).reshape(-1, H, W, C).permute(0, 3, 1, 2)


def _as5(x: torch.Tensor, B: int, Db: int) -> torch.Tensor:
    """(B Db, C, H, W) channels-last -> (B, Db, C, H, W) view."""
    C, H, W = x.shape[1:]
    return x.permute(0, 2, 3, 1).reshape(B, Db, H, W, C).permute(0, 1, 4, 2, 3)


def _as6(x: torch.Tensor, B: int, N: int, Db: int) -> torch.Tensor:
    """(B N Db, C, H, W) channels-last -> (B, N, Db, C, H, W) view."""
    C, H, W = x.shape[1:]
    return x.permute(0, 2, 3, 1).reshape(B, N, Db, H, W, C).permute(0, 1, 2, 5, 3, 4)

