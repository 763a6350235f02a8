"""Fused CPU kernels of the fast sweep (``cpu_kernels.cpp``), compiled on first use, with a fallback.

Two stages of a plane make several passes over the block's squared feature differences, a
(B N P, C, H, W) tensor that does not fit any cache: warping (``grid_sample``), subtraction of the
reference and squaring, and later the view-weighted sum over the sources. :func:`warp_sqdiff` and
:func:`weighted_cost` do each in one pass, with the same arithmetic term for term
(``tests/test_cpu_kernels.py`` compares them bit for bit with the PyTorch ops). Two more replace chains
of small elementwise ops: :func:`lstm_update`, each cell's LSTM update in one pass over its gates (its own
vectorised exp: within 1e-6 of PyTorch's sigmoid and tanh), and :func:`view_weight_tail`, the view-weight
network after its first convolution (within 1e-5). :class:`mvs.model.fast_sweep.FastSweep` uses them on
CPU tensors when they load, and the PyTorch ops otherwise.

They are compiled with ``torch.utils.cpp_extension`` (a C++ compiler and ninja are needed: Debian's
``g++`` and ``ninja-build``; 30 s to a minute, once per machine) into a private temporary folder, then
moved atomically into the cache (``$NR2_KERNEL_CACHE``, default ``~/.cache/nr2/kernels``) under a name
that hashes the source, the flags and the torch version. A process killed while compiling therefore
leaves no lock behind, and a later process simply compiles again. ``NR2_CPU_KERNELS=0`` turns them off;
when the compiler is missing or fails, a warning names why and the PyTorch ops are used.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import shutil
import sys
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import torch

from mvs.check import check_shapes
from mvs.model.precision import cpu_flags

SOURCE = Path(__file__).with_name("cpu_kernels.cpp")
ENV_SWITCH = "NR2_CPU_KERNELS"
ENV_CACHE = "NR2_KERNEL_CACHE"

_lock = threading.Lock()
_module: ModuleType | None = None
_error: str | None = None
_tried = False


def compile_flags() -> list[str]:
    """-O3, plus AVX2/FMA code (x86-64-v3) where this CPU has them; nothing narrower than the machine's.

    ``-fno-trapping-math`` lets the compiler turn the clamps of ``exp_vec`` into vector selects; it changes
    no result (no reassociation, no contraction: the bit-identical kernels stay bit-identical).
    """
    flags = ["-O3", "-fopenmp-simd", "-fno-trapping-math"]
    if platform.machine() in ("x86_64", "AMD64") and {"avx2", "fma", "bmi2"} <= cpu_flags():
        flags.append("-march=x86-64-v3")
    return flags


def cache_dir() -> Path:
    """Where compiled kernels are kept (``$NR2_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/nr2/kernels``)."""
    if os.environ.get(ENV_CACHE):
        return Path(os.environ[ENV_CACHE])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "nr2" / "kernels"


def module_name() -> str:
    """The extension's name: a hash of what it is built from (a change of any rebuilds it)."""
    key = "\n".join([SOURCE.read_text(), " ".join(compile_flags()), torch.__version__, sys.version])
    return "nr2_cpu_kernels_" + hashlib.sha256(key.encode()).hexdigest()[:16]


def _import(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path}: not a loadable extension")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _build(name: str, target: Path) -> ModuleType:
    from torch.utils.cpp_extension import load

    target.parent.mkdir(parents=True, exist_ok=True)
    build = Path(tempfile.mkdtemp(prefix=name + "_", dir=target.parent))
    try:
        module = load(name=name, sources=[str(SOURCE)], extra_cflags=compile_flags(), build_directory=str(build),
                      verbose=False)
        built = build / f"{name}.so"
        if built.exists():
            staged = target.with_suffix(f".{os.getpid()}.tmp")
            shutil.copyfile(built, staged)
            os.replace(staged, target)  # atomic: a reader sees the whole file or none
        return module
    finally:
        shutil.rmtree(build, ignore_errors=True)


def load() -> ModuleType | None:
    """The compiled kernels, or None (turned off, or they could not be built: see :func:`error`)."""
    global _module, _error, _tried
    with _lock:
        if _tried:
            return _module
        _tried = True
        if os.environ.get(ENV_SWITCH, "1") == "0":
            _error = f"turned off by {ENV_SWITCH}=0"
            return None
        name = module_name()
        target = cache_dir() / f"{name}.so"
        try:
            _module = _import(name, target) if target.exists() else _build(name, target)
        except Exception as exc:  # no compiler, no ninja, a read-only cache...: the PyTorch ops instead
            _error = f"{type(exc).__name__}: {str(exc).strip()[:300]}"
            warnings.warn(f"fused CPU kernels unavailable, using the PyTorch ops ({_error})", RuntimeWarning,
                          stacklevel=2)
            _module = None
        return _module


def error() -> str | None:
    """Why :func:`load` gave None (None when the kernels loaded or were not tried)."""
    return _error


def warp_sqdiff(src: torch.Tensor, grid: torch.Tensor, ref: torch.Tensor, N: int, P: int) -> torch.Tensor:
    """Warp every source to a chunk of planes, subtract the reference, square: one pass.

    Args:
        src: (B N, Hs, Ws, C) float32 NHWC source features.
        grid: (B N, P H, W, 2) float32 ``grid_sample`` coordinates (align_corners=True) of the P planes.
        ref: (B, H, W, C) float32 NHWC reference features.
        N: sources per reference; P: planes of the chunk.

    Returns:
        (B, N, P, H, W, C) float32: ``(grid_sample(src, grid) - ref) ** 2`` in the memory order of the
        channels-last (B N P, C, H, W) batch.
    """
    sizes = check_shapes([(src, "BN Hs Ws C", "src"), (grid, "BN PH W 2", "grid"), (ref, "B H W C", "ref")])
    if sizes["BN"] != sizes["B"] * N or sizes["PH"] != P * sizes["H"]:
        raise ValueError(f"warp_sqdiff: {sizes} do not fit N={N}, P={P}")
    module = load()
    if module is None:
        raise RuntimeError(f"the fused CPU kernels are unavailable ({_error})")
    return module.warp_sqdiff(_ready(src), _ready(grid), _ready(ref), N, P)


def weighted_cost(sq: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The negated view-weighted cost maps ``-sum_n sq_n (1 + w_n) / N``: one pass.

    Args:
        sq: (B, N, P, H, W, C) float32 squared differences (from :func:`warp_sqdiff`).
        weight: (B, N, P, H, W) float32 view weights.

    Returns:
        (B, P, H, W, C) float32, the memory order of the channels-last (B P, C, H, W) cost maps.
    """
    check_shapes([(sq, "B N P H W C", "sq"), (weight, "B N P H W", "weight")])
    module = load()
    if module is None:
        raise RuntimeError(f"the fused CPU kernels are unavailable ({_error})")
    return module.weighted_cost(_ready(sq), _ready(weight))


def lstm_update(
    gates: torch.Tensor, c: torch.Tensor | None, extra: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ConvLSTM update of one cell (``lstm_pointwise`` of :mod:`mvs.model.fast_sweep`) in one pass.

    Sigmoid and tanh use the kernel's own vectorised exp (about 2 ulp), so the result is within about 1e-6
    of PyTorch's, not bit-identical (``tests/test_cpu_kernels.py``).

    Args:
        gates: (B, 4 hd, H, W) float32 channels-last pre-activations i, f, o, g.
        c: (B, hd, H, W) float32 channels-last cell state, updated in place; None for the first plane.
        extra: (B, hd, H, W) float32 added to the cell state (the non-local term), or None.

    Returns:
        (h, c): (B, hd, H, W) float32 channels-last each; ``c`` is the argument itself when one was given.
    """
    check_shapes([(gates, "B G H W", "gates")]
                 + [(t, "B hd H W", name) for t, name in ((c, "c"), (extra, "extra")) if t is not None])
    if gates.shape[1] % 4:
        raise ValueError(f"lstm_update: gates must have 4 hd channels, got {gates.shape[1]}")
    module = load()
    if module is None:
        raise RuntimeError(f"the fused CPU kernels are unavailable ({_error})")
    empty = gates.new_empty(0)
    nhwc = [_nhwc(t) if t is not None else empty for t in (gates, c, extra)]
    h, c_new = module.lstm_update(*nhwc)
    if c is not None and c_new.data_ptr() != c.data_ptr():  # c was not channels-last: copy the result back
        c.copy_(c_new.permute(0, 3, 1, 2))
        c_new = c
    else:
        c_new = c_new.permute(0, 3, 1, 2) if c is None else c
    return h.permute(0, 3, 1, 2), c_new


@dataclass(frozen=True)
class ViewWeightTail:
    """The parameters of the view-weight network after its first convolution, packed for :func:`view_weight_tail`.

    Built once per set of weights (:meth:`of`; :meth:`mvs.model.fast_sweep.FastSweep.refresh` keeps one), not
    once per block of planes.

    Attributes:
        gn: (3, 2, C) the GroupNorms' affine maps (weight, bias) of ``norm_in``, ``res_norm1``, ``res_norm2``.
        w1, w2: (C, C) the residual block's 1x1 convolutions. w_out: (C,) the output 1x1 convolution.
        b_out: its bias (0 without one). groups, eps: the GroupNorms' shared groups and epsilon.
    """

    gn: torch.Tensor
    w1: torch.Tensor
    w2: torch.Tensor
    w_out: torch.Tensor
    b_out: float
    groups: int
    eps: float

    @classmethod
    def of(cls, net) -> ViewWeightTail:
        """Pack a :class:`~mvs.model.cost.ViewWeightNet`'s parameters (a copy: later changes of the
        network need a new pack).

        Raises:
            ValueError: its three GroupNorms differ in groups or eps, or one has no affine map.
        """
        norms = (net.norm_in, net.res_norm1, net.res_norm2)
        if len({(n.num_groups, n.eps) for n in norms}) != 1 or not all(n.affine for n in norms):
            raise ValueError("view_weight_tail: the three GroupNorms must share groups and eps, with affine maps")
        C = net.res1.weight.shape[0]
        return cls(
            gn=torch.stack([torch.stack([n.weight, n.bias]) for n in norms]).detach().float().contiguous(),
            w1=net.res1.weight.detach().float().reshape(C, C).contiguous(),
            w2=net.res2.weight.detach().float().reshape(C, C).contiguous(),
            w_out=net.conv_out.weight.detach().float().reshape(C).contiguous(),
            b_out=float(net.conv_out.bias.detach()[0]) if net.conv_out.bias is not None else 0.0,
            groups=norms[0].num_groups,
            eps=float(norms[0].eps),
        )


def view_weight_tail(x: torch.Tensor, tail: ViewWeightTail) -> torch.Tensor:
    """The view-weight network after its first convolution, in four passes per image.

    ``relu(GN(x))``, the residual block of two 1x1 convolutions with GroupNorms, the 1x1 output convolution
    and the sigmoid of :class:`mvs.model.cost.ViewWeightNet`; GroupNorm statistics in float64 like
    :func:`mvs.model.fast_sweep.group_norm_nhwc` (within about 1e-6 of the ops, ``tests/test_cpu_kernels.py``).

    Args:
        x: (M, C, H, W) float32 output of ``net.conv_in`` (channels-last avoids a copy), C <= 16.
        tail: the network's packed parameters (:meth:`ViewWeightTail.of`), C matching ``x``.

    Returns:
        (M, 1, H, W) float32 view weights in (0, 1).
    """
    check_shapes([(x, "M C H W", "x"), (tail.w1, "C C", "tail.w1")])
    module = load()
    if module is None:
        raise RuntimeError(f"the fused CPU kernels are unavailable ({_error})")
    out = module.view_weight_tail(_nhwc(x), tail.w1, tail.w2, tail.w_out, tail.b_out, tail.gn, tail.groups, tail.eps)
    return out.unsqueeze(1)


def _nhwc(x: torch.Tensor) -> torch.Tensor:
    """The (B, H, W, C) NHWC view of a float32 CPU (B, C, H, W) tensor (a copy unless channels-last)."""
    return _ready(x.permute(0, 2, 3, 1))


def _ready(x: torch.Tensor) -> torch.Tensor:
    if x.device.type != "cpu" or x.dtype != torch.float32:
        raise ValueError(f"the fused CPU kernels take float32 CPU tensors, got {x.dtype} on {x.device}")
    return x.contiguous()


if __name__ == "__main__":  # `python -m mvs.model.cpu_kernels`: compile now (e.g. while building an image)
    loaded = load()
    print(f"{module_name()}: {'ready in ' + str(cache_dir()) if loaded else 'unavailable: ' + str(_error)}")
    sys.exit(0 if loaded else 1)
