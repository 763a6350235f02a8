"""Depth-engine benchmark: profile, side-by-side speed-up against a baseline checkout, scale table.

Every measurement runs in a fresh subprocess (its peak resident memory is its own). Modes:

- ``--profile``: where a view's time goes, per stage, for the baseline engine (``--base``) and this one,
  with the FLOPs of the recurrent part (counted by ``torch.utils.flop_counter``) against the machine's
  peak (a large matmul and a large convolution timed in the same run).
- ``--compare``: whole views, baseline and this engine interleaved (A B A B ...), same inputs, same
  precision and threads; the depth maps of both are compared, and scored against the ground truth.
- ``--scale``: seconds per view and peak memory over image size and D.

Results go to ``docs/benchmarks_data/*.json``; ``--out docs/benchmarks.md`` renders every result there.

    git worktree add /tmp/nr2_base 3aa222e
    .venv/bin/python benchmarks/depth_benchmark.py --base /tmp/nr2_base --profile --compare --scale \\
        --out docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "benchmarks_data"
CHECKPOINT = ROOT / "mvs" / "weights" / "nr2net.pt"
# The weights shipped before 2026-12-16 (`git show 733e82a:mvs/weights/nr2net.pt`): the baseline commit's
# network loads them (it has a head bias the shipped network dropped), so side-by-side runs use them.
OLD_WEIGHTS_SHA256 = "828de6dd91a4d81cc023b21f1ebead0a0278026349a4ccd4dffaee5834496bed"
# The stage names of mvs.model.fast_sweep.SECTION_NAMES between the feature net and the WTA, written out
# rather than imported: this script also runs against a baseline checkout that has no fast_sweep module.
# tests/test_benchmark_sections.py keeps the two lists equal.
PROFILE_SECTIONS = (
    "feature net (per view)",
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
    "online WTA",
)
RECURRENT = ("cell 0 input gates (per block)", "cell 0", "cell 1", "cell 2", "cell 3", "cell 4",
             "U-Net glue (pool, upsample, head)")


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _cpu_name(m: dict) -> str:
    """The CPU of a recorded machine, with its vector ISA when recorded."""
    return f"{m['cpu']} ({m['isa']})" if "isa" in m else m["cpu"]


def machine() -> dict:
    import torch

    cpu = "unknown"
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    from mvs.model.precision import cpu_flags, cpu_has_bf16

    flags = cpu_flags()
    isa = next((name for name, flag in (("AVX-512", "avx512f"), ("AVX2", "avx2")) if flag in flags), "no AVX2")
    return {"cpu": cpu, "cores": os.cpu_count(), "torch": torch.__version__, "python": platform.python_version(),
            "loadavg": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "isa": isa, "native_bf16": cpu_has_bf16()}


# ---------------------------------------------------------------- inside a subprocess


def _scene(width: int, height: int, views: int, synthetic: bool):
    """(images, cameras, gt depth of view 0 or None): a synthetic scene, or random images on a rig."""
    import numpy as np

    from mvs.io.cams import Camera

    if synthetic:
        from mvs.synth import generate_sample

        sample = generate_sample(3_000_000, kind="object", views=views, size=(width, height))
        order = [0] + [s for s, _ in sample.pairs[0]][: views - 1]
        return [sample.images[v] for v in order], [sample.cameras[v] for v in order], sample.gt_depths[0]
    f = 1.2 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    rng = np.random.default_rng(0)
    cams = []
    for v in range(views):
        E = np.eye(4)
        E[0, 3] = 0.1 * v
        cams.append(Camera(K=K, cam_T_world=E, depth_min=1.0, depth_max=6.0))
    return [rng.integers(0, 255, (height, width, 3), dtype=np.uint8) for _ in range(views)], cams, None


class _Clock:
    """CPU seconds per named section (the engine runs single-stream on the CPU, so CPU time is op time)."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}
        self.flops: dict[str, int] = {}
        self.counter = None

    @contextlib.contextmanager
    def section(self, name: str):
        f0 = self.counter.get_total_flops() if self.counter is not None else 0
        t0 = time.process_time()
        try:
            yield
        finally:
            self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - t0
            if self.counter is not None:
                self.flops[name] = self.flops.get(name, 0) + self.counter.get_total_flops() - f0


def _wrap(obj, attr: str, clock: _Clock, name: str) -> None:
    fn = getattr(obj, attr)

    def timed(*a, **k):
        with clock.section(name):
            return fn(*a, **k)

    setattr(obj, attr, timed)


def _instrument_reference(model, clock: _Clock) -> None:
    """Section timers around the reference engine's stages (works on the baseline checkout too)."""
    import mvs.model.nr2net as nr2

    _wrap(nr2, "warp_to_reference", clock, "warping")
    _wrap(nr2, "cost_maps", clock, "cost map + view weights")
    cells = model.regularizer.cells
    _wrap(cells[0], "input_gates", clock, "cell 0 input gates (per block)")
    _wrap(cells[0], "step", clock, "cell 0")
    for k in range(1, 5):
        _wrap(cells[k], "forward", clock, f"cell {k}")
    _wrap(model.regularizer, "step", clock, "_unet step")
    if model.attention is not None:
        _wrap(model.attention, "forward", clock, "depth attention")


def _estimator(model, num_depth: int, views: int, engine: str, compile: bool = False, precision: str = "fp32"):
    from mvs.inference import DepthEstimator, InferenceOptions

    kw = {"num_depth": num_depth, "num_src": views - 1, "precision": precision, "device": "cpu"}
    if engine == "new":
        kw["engine"] = "fast"
        kw["compile"] = compile
    return DepthEstimator(model, InferenceOptions(**kw))


class _ConvRecorder:
    """Records every 2-D convolution of a sweep (shape, memory format, weights, settings) while it runs, then
    times each distinct one alone: the floor of an engine built on this library's convolutions.

    Used as a context manager around the timed view (the feature net has run before it: only the sweep's
    convolutions are recorded); :meth:`replay` gives the per-plane figures.
    """

    def __init__(self) -> None:
        self.calls: dict[tuple, list] = {}

    def __enter__(self):
        import torch
        import torch.nn.functional as F

        self._F, self._orig = F, F.conv2d

        def recording(x, weight, bias=None, stride=1, padding=0, dilation=1, groups=1):
            cl = x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()
            key = (tuple(x.shape), x.dtype, cl, id(weight), bias is not None, str(stride), str(padding),
                   str(dilation), groups)
            if key in self.calls:
                self.calls[key][0] += 1
            else:
                self.calls[key] = [1, weight, bias, stride, padding, dilation, groups]
            return self._orig(x, weight, bias, stride, padding, dilation, groups)

        F.conv2d = recording
        return self

    def __exit__(self, *exc) -> None:
        self._F.conv2d = self._orig

    def replay(self, planes: int) -> dict:
        """Each recorded convolution timed alone (best of 5, CPU time, random inputs of its shape and
        memory format): {ms_per_plane, gflop_per_plane, gflops, convs_per_plane, shapes}."""
        import torch

        total_s, total_flop, shapes = 0.0, 0, []
        with torch.inference_mode():
            for key, (count, w, b, stride, padding, dilation, groups) in self.calls.items():
                shape, dtype, cl = key[0], key[1], key[2]
                x = torch.randn(shape, dtype=dtype)
                if cl:
                    x = x.contiguous(memory_format=torch.channels_last)
                out = self._orig(x, w, b, stride, padding, dilation, groups)
                best = math.inf
                for _ in range(5):
                    t0 = time.process_time()
                    self._orig(x, w, b, stride, padding, dilation, groups)
                    best = min(best, time.process_time() - t0)
                flop = 2 * out.numel() * (w.shape[1] * w.shape[2] * w.shape[3])
                total_s += count * best
                total_flop += count * flop
                shapes.append({"input": list(shape), "weight": list(w.shape), "calls": count,
                               "ms": 1e3 * best, "gflops": flop / best / 1e9 if best > 0 else 0.0})
        return {"ms_per_plane": 1e3 * total_s / planes, "gflop_per_plane": total_flop / planes / 1e9,
                "gflops": total_flop / total_s / 1e9 if total_s else 0.0,
                "convs_per_plane": sum(v[0] for v in self.calls.values()) / planes,
                "shapes": sorted(shapes, key=lambda r: -r["ms"] * r["calls"])}


def run_view(spec: dict) -> dict:
    """One whole reference view (after a warm-up), optionally profiled by section, in this process."""
    import numpy as np
    import torch

    import mvs.inference as inference
    from mvs.model.checkpoint import load_model

    torch.set_num_threads(spec["threads"])
    engine = spec["engine"]
    model = load_model(spec["checkpoint"])[0].eval()
    images, cams, gt = _scene(spec["width"], spec["height"], spec["views"], spec.get("synthetic", False))
    srcs = list(range(1, spec["views"]))
    clock = _Clock()
    compile = spec.get("compile", False)
    precision = spec.get("precision", "fp32")
    est = _estimator(model, spec["num_depth"], spec["views"], engine, compile, precision)
    warm = _estimator(model, model.cfg.block_size, spec["views"], engine, compile, precision)
    if compile:  # the same compiled stages for the warm-up and the timed view
        warm._fast = est._fast
    for v, (im, cam) in enumerate(zip(images, cams, strict=True)):
        warm.add_view(v, im, cam)
    w0 = time.perf_counter()
    warm.estimate(0, srcs)  # one-off kernel selection, allocations (and compilation), not part of the timing
    warm_seconds = time.perf_counter() - w0
    for v, (im, cam) in enumerate(zip(images, cams, strict=True)):
        est.add_view(v, im, cam)
    t0 = time.process_time()
    w0 = time.perf_counter()
    for v in range(spec["views"]):
        est.features(v)
    feat_cpu, feat_wall = (time.process_time() - t0) / spec["views"], (time.perf_counter() - w0) / spec["views"]
    profiled = spec.get("profile", False)
    if profiled:
        if engine == "new":
            sections = clock.section
        else:
            _instrument_reference(model, clock)
            sections = None
        _wrap(inference.OnlineWTA, "update", clock, "online WTA")
    recorder = _ConvRecorder() if spec.get("conv_floor") else None
    if recorder is not None:
        recorder.__enter__()
    if spec.get("count_flops"):
        from torch.utils.flop_counter import FlopCounterMode

        clock.counter = FlopCounterMode(display=False)
        clock.counter.__enter__()
    before = rss_mib()
    t0, w0 = time.process_time(), time.perf_counter()
    refs = spec.get("refs", 1)
    if refs > 1:  # several references through one sweep: each with the other views as its sources
        ids = list(range(spec["views"]))
        result = est.estimate_many(ids[:refs], [[s for s in ids if s != r] for r in ids[:refs]])[0]
    elif profiled and engine == "new":
        result = est.estimate_many([0], [srcs], sections)[0]
    else:
        result = est.estimate(0, srcs)
    cpu, wall = (time.process_time() - t0) / refs, (time.perf_counter() - w0) / refs
    if clock.counter is not None:
        clock.counter.__exit__(None, None, None)
    if recorder is not None:
        recorder.__exit__(None, None, None)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"cpu_seconds": cpu, "seconds": wall, "feature_cpu_seconds": feat_cpu, "feature_seconds": feat_wall,
           "peak_mib": peak, "added_mib": peak - before, "sections": clock.cpu, "flops": clock.flops,
           "loadavg": os.getloadavg(), "warmup_seconds": warm_seconds,
           "compiled": bool(compile and est._fast is not None and est._fast.compiled)}
    if "_unet step" in clock.cpu:  # the reference engine: the U-Net glue is its step minus the cells
        step = clock.cpu.pop("_unet step")
        clock.cpu["U-Net glue (pool, upsample, head)"] = step - sum(clock.cpu.get(f"cell {k}", 0.0) for k in range(5))
        if "_unet step" in clock.flops:
            fstep = clock.flops.pop("_unet step")
            clock.flops["U-Net glue (pool, upsample, head)"] = fstep - sum(
                clock.flops.get(f"cell {k}", 0) for k in range(5))
    if recorder is not None:
        out["conv_floor"] = recorder.replay(spec["num_depth"])
    if spec.get("save"):
        np.savez(spec["save"], depth=result.depth, confidence=result.confidence,
                 gt=gt if gt is not None else np.zeros(0))
    return out


def run_peak(spec: dict) -> dict:
    """The machine's fp32 peak in this process: a 2048^3 matmul and a 64->64 3x3 conv at 320x256 (NHWC)."""
    import torch

    torch.set_num_threads(spec["threads"])

    def best(fn, n=5) -> float:
        fn()
        t = []
        for _ in range(n):
            t0 = time.process_time()
            fn()
            t.append(time.process_time() - t0)
        return min(t)

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    mm = 2 * 2048**3 / best(lambda: a @ b) / 1e9
    conv = torch.nn.Conv2d(64, 64, 3, padding=1).to(memory_format=torch.channels_last)
    x = torch.randn(1, 64, 256, 320).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        cv = 2 * 64 * 64 * 9 * 256 * 320 / best(lambda: conv(x)) / 1e9
    big = torch.randn(64 * 2**20)  # 256 MiB
    dst = torch.empty_like(big)
    copy = 2 * big.numel() * 4 / best(lambda: dst.copy_(big)) / 1e9  # read + write
    return {"matmul_gflops": mm, "conv_gflops": cv, "copy_gbs": copy}


# ---------------------------------------------------------------- the driver


@contextlib.contextmanager
def paused(pid_file: Path | None):
    """SIGSTOP the process whose pid is in ``pid_file`` (a background job sharing the cores) for the block."""
    import signal

    pid = None
    if pid_file is not None and pid_file.exists():
        with contextlib.suppress(ValueError):
            pid = int(pid_file.read_text().split()[0])
    if pid is not None:
        try:
            os.kill(pid, signal.SIGSTOP)
        except OSError:
            pid = None
    try:
        yield
    finally:
        if pid is not None:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGCONT)


def sub(spec: dict, base: Path | None) -> dict:
    env = dict(os.environ)
    if spec.get("engine") == "base":
        if base is None:
            raise SystemExit("--base DIR (a checkout of the baseline commit) is needed for this mode")
        env["PYTHONPATH"] = str(base)
    else:
        env["PYTHONPATH"] = str(ROOT)
    cmd = [sys.executable, __file__, "--one", json.dumps(spec)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    if proc.returncode:
        raise SystemExit(f"benchmark subprocess failed ({spec}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def do_profile(args) -> dict:
    common = {"width": 320, "height": 256, "views": args.views, "threads": args.threads,
              "checkpoint": str(args.checkpoint), "num_depth": args.profile_planes, "profile": True}
    out = {"machine": machine(), "threads": args.threads, "planes": args.profile_planes, "views": args.views,
           "checkpoint_sha256": checkpoint_sha256(args.checkpoint)}
    out["peak"] = sub({"mode": "peak", "threads": args.threads}, None)
    for engine in ("base", "new"):
        out[engine] = sub({**common, "engine": engine}, args.base)
        out[engine + "_flops"] = sub({**common, "engine": engine, "count_flops": True, "num_depth": 8,
                                      "profile": True}, args.base)["flops"]
        # Dispatch / Python cost per plane: the same sweep at 16x16, where the kernels themselves are tiny.
        tiny = sub({**common, "engine": engine, "width": 16, "height": 16, "profile": False}, args.base)
        out[engine + "_tiny_plane_ms"] = 1e3 * tiny["cpu_seconds"] / args.profile_planes
        print(f"profile {engine}: {out[engine]['cpu_seconds']:.1f} s CPU for {args.profile_planes} planes", flush=True)
    if args.bf16:  # the new engine under bf16 autocast: where its time goes on a CPU with native bf16
        out["new_bf16"] = sub({**common, "engine": "new", "precision": "bf16"}, args.base)
        print(f"profile new bf16: {out['new_bf16']['cpu_seconds']:.1f} s CPU", flush=True)
    # Several reference views through one sweep (the same FLOPs per view; fewer, larger kernel calls).
    for refs in (1, 2):
        res = sub({**common, "engine": "new", "refs": refs, "profile": False}, args.base)
        out[f"new_refs{refs}_ms_per_plane"] = 1e3 * res["cpu_seconds"] / args.profile_planes
    print(f"profile batching: {out['new_refs1_ms_per_plane']:.0f} vs {out['new_refs2_ms_per_plane']:.0f} ms/plane/view",
          flush=True)
    if args.compiled:
        res = sub({**common, "engine": "new", "compile": True, "profile": False}, args.base)
        out["new_compiled"] = {"ms_per_plane": 1e3 * res["cpu_seconds"] / args.profile_planes,
                               "compile_seconds": res["warmup_seconds"], "compiled": res["compiled"]}
        print(f"profile new+compile: {out['new_compiled']}", flush=True)
    # The convolutions of the new engine's sweep, each timed alone: the floor of any engine built on them.
    out["conv_floor"] = sub({**common, "engine": "new", "conv_floor": True, "profile": False}, args.base)["conv_floor"]
    print(f"profile conv floor: {out['conv_floor']['ms_per_plane']:.1f} ms/plane", flush=True)
    out["peak_after"] = sub({"mode": "peak", "threads": args.threads}, None)
    return out


def do_compare(args) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="nr2_cmp_"))
    common = {"width": 320, "height": 256, "views": args.views, "threads": args.threads, "synthetic": True,
              "checkpoint": str(args.checkpoint), "num_depth": args.compare_depth}
    runs = []
    partial = DATA / "compare_runs.json"
    for rep in range(args.reps):
        with paused(args.pause_pid_file):  # one A B pair per pause of the background work
            for engine in ENGINES[: 3 if args.bf16 else 2]:
                spec = {**common, "engine": "new" if engine == "new_bf16" else engine,
                        "precision": "bf16" if engine == "new_bf16" else "fp32",
                        "save": str(tmp / f"{engine}{rep}.npz")}
                res = sub(spec, args.base)
                res.update(engine=engine, rep=rep)
                runs.append(res)
                partial.write_text(json.dumps(runs, indent=1) + "\n")
                print(f"compare {engine} #{rep}: {res['seconds']:.1f} s wall, {res['cpu_seconds']:.1f} s CPU, "
                      f"load {res['loadavg'][0]:.1f}", flush=True)
    import numpy as np

    from mvs.metrics.scores import depth_scores

    a, b = np.load(tmp / "base0.npz"), np.load(tmp / "new0.npz")
    rel = np.abs(a["depth"] - b["depth"]) / a["depth"]
    saved = {e: np.load(tmp / f"{e}0.npz") for e in ENGINES if (tmp / f"{e}0.npz").exists()}
    quality = {e: depth_scores(z["depth"], z["gt"]).figures() for e, z in saved.items()}
    same = {"max_rel_depth": float(rel.max()), "median_rel_depth": float(np.median(rel)),
            "share_rel_below_1e-4": float((rel < 1e-4).mean()),
            "max_abs_confidence": float(np.abs(a["confidence"] - b["confidence"]).max()),
            "repeat_identical": bool(np.array_equal(np.load(tmp / "new0.npz")["depth"],
                                                    np.load(tmp / f"new{args.reps - 1}.npz")["depth"]))}
    out = {"machine": machine(), "threads": args.threads, "views": args.views, "D": args.compare_depth,
           "runs": runs, "agreement": same, "quality": quality,
           "checkpoint_sha256": checkpoint_sha256(args.checkpoint)}
    if "new_bf16" in saved:  # bf16 against the fp32 maps of the same engine (the stated tolerance)
        c = saved["new_bf16"]
        rel16 = np.abs(c["depth"] - b["depth"]) / b["depth"]
        out["agreement_bf16"] = {"median_rel_depth": float(np.median(rel16)),
                                 "share_rel_below_1e-2": float((rel16 < 1e-2).mean()),
                                 "max_abs_confidence": float(np.abs(c["confidence"] - b["confidence"]).max())}
    return out


ENGINES = ("base", "new", "new_bf16")
"""The engines a side-by-side run times: the baseline, this checkout in fp32, and (``--bf16``) in bf16."""

SCALE_SIZES = ((160, 128), (320, 256), (640, 512))
SCALE_DEPTHS = (64, 128, 256, 512)


def do_scale(args) -> dict:
    rows = []
    for w, h in SCALE_SIZES:
        for d in SCALE_DEPTHS:
            full = (w * h <= 160 * 128 and d != 256) or (w * h <= 320 * 256 and d <= 64)
            planes = d if full else args.scale_planes
            res = sub({"width": w, "height": h, "views": args.views, "threads": args.threads, "engine": "new",
                       "checkpoint": str(args.checkpoint), "num_depth": planes}, None)
            per_plane = (res["cpu_seconds"]) / planes
            rows.append({"size": f"{w}x{h}", "D": d, "planes_run": planes, "full": full,
                         "cpu_s_per_view": res["feature_cpu_seconds"] + res["cpu_seconds"] * d / planes,
                         "ms_per_plane": 1e3 * per_plane, "peak_mib": res["peak_mib"], "added_mib": res["added_mib"],
                         "loadavg": res["loadavg"]})
            print(f"scale {w}x{h} D={d}: {rows[-1]['cpu_s_per_view']:.1f} s CPU/view "
                  f"({'full' if full else f'{planes} planes'}), peak {res['peak_mib']:.0f} MiB", flush=True)
    return {"machine": machine(), "threads": args.threads, "views": args.views, "rows": rows}


# ---------------------------------------------------------------- rendering


def _svg_plot(rows: list[dict], path: Path) -> None:
    """A log-log plot of CPU seconds per view against D, one line per image size (plain SVG)."""
    import math

    W, H, L, B = 560, 360, 70, 50
    xs = [math.log2(d) for d in SCALE_DEPTHS]
    ys = [math.log10(r["cpu_s_per_view"]) for r in rows]
    y0, y1 = math.floor(min(ys)), math.ceil(max(ys))
    x0, x1 = min(xs), max(xs)

    def px(x: float, y: float) -> tuple[float, float]:
        return L + (x - x0) / (x1 - x0) * (W - L - 20), H - B - (y - y0) / (y1 - y0) * (H - B - 20)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" '
             f'font-size="12"><rect width="{W}" height="{H}" fill="white"/>']
    for d in SCALE_DEPTHS:
        x, _ = px(math.log2(d), y0)
        parts.append(f'<line x1="{x}" y1="20" x2="{x}" y2="{H - B}" stroke="#ddd"/>'
                     f'<text x="{x}" y="{H - B + 16}" text-anchor="middle">{d}</text>')
    for e in range(y0, y1 + 1):
        _, y = px(x0, e)
        parts.append(f'<line x1="{L}" y1="{y}" x2="{W - 20}" y2="{y}" stroke="#ddd"/>'
                     f'<text x="{L - 6}" y="{y + 4}" text-anchor="end">{10.0 ** e:g}</text>')
    parts.append(f'<text x="{(W + L) / 2}" y="{H - 12}" text-anchor="middle">depth planes D</text>'
                 f'<text x="16" y="{H / 2}" transform="rotate(-90 16 {H / 2})" text-anchor="middle">'
                 f'CPU s / view</text>')
    colours = ("#1f77b4", "#d62728", "#2ca02c")
    for (w, h), colour in zip(SCALE_SIZES, colours, strict=True):
        pts = [px(math.log2(r["D"]), math.log10(r["cpu_s_per_view"])) for r in rows if r["size"] == f"{w}x{h}"]
        parts.append('<polyline fill="none" stroke="{}" stroke-width="2" points="{}"/>'.format(
            colour, " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)))
        x, y = pts[-1]
        parts.append(f'<text x="{x - 4}" y="{y - 8}" text-anchor="end" fill="{colour}">{w}x{h}</text>')
    parts.append("</svg>")
    path.write_text("\n".join(parts) + "\n")


def checkpoint_sha256(path: Path = CHECKPOINT) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _weights_note(data: dict | None) -> str:
    """Which weights the measurements used (the speed does not depend on them; the depth figures do)."""
    sha = (data or {}).get("checkpoint_sha256")
    if sha is None:  # measured before the runs recorded it
        return ("The runs below used the weights shipped before 2026-12-16's step-190 weights (`git show "
                "733e82a:mvs/weights/nr2net.pt`): the speed does not depend on the weights; the depth figures "
                "against the ground truth do.")
    if sha == checkpoint_sha256():
        return f"The runs below used the shipped weights (SHA-256 {sha[:12]})."
    if sha == OLD_WEIGHTS_SHA256:
        return (f"The runs below used the weights shipped before 2026-12-16's step-190 weights (SHA-256 {sha[:12]}, "
                "`git show 733e82a:mvs/weights/nr2net.pt`), which the baseline engine can load (the shipped ones "
                "have no head bias, which the baseline's network requires): the speed does not depend on the "
                "weights; the depth figures against the ground truth do.")
    return f"The runs below used weights that are not the shipped ones (SHA-256 {sha[:12]})."


def render() -> str:
    def load(name: str) -> dict | None:
        p = DATA / f"{name}.json"
        return json.loads(p.read_text()) if p.exists() else None

    prof, cmp, scale = load("profile"), load("compare"), load("scale")
    lines = ["# Depth-engine benchmark", "",
             "Written by `benchmarks/depth_benchmark.py` from the measurements in `docs/benchmarks_data/`.",
             "Baseline = the engine at commit 3aa222e (main before issue 10), loaded from a `git worktree` of it",
             "in the same benchmark run; new = this checkout (`InferenceOptions(engine=\"fast\")`, the default).",
             "Both run the same checkpoint, fp32, the same inputs and the same number of threads. CPU s is the",
             "process CPU time (the machine is shared; CPU time is far less sensitive to other load than wall",
             "time, and with one thread it is the engine's own op time). " + _weights_note(cmp or prof), "",
             "The machines differ from session to session (an AMD EPYC with AVX2 only, an Intel Xeon with AVX-512",
             "and AMX-BF16): compare figures within one run only. The earlier run on the Xeon, with bf16, is kept",
             "in [benchmarks_xeon_amx.md](benchmarks_xeon_amx.md).", ""]
    if cmp:
        m = cmp["machine"]
        runs = cmp["runs"]
        lines += [f"## Side by side: 320x256, D = {cmp['D']}, {cmp['views'] - 1} sources, fp32, "
                  f"{cmp['threads']} thread(s)", "",
                  f"Machine: {_cpu_name(m)}, {m['cores']} cores, torch {m['torch']}, {m['date']}; load average "
                  f"(1 min) before: {m['loadavg'][0]:.1f}. Runs interleaved A B A B; synthetic scene (seed 3000000, "
                  "object) so the depth maps can be scored against the ground truth.", "",
                  "| run | engine | s / view (wall) | CPU s / view | load (1 min) | peak MiB |",
                  "|---|---|---|---|---|---|"]
        for r in runs:
            lines.append(f"| {r['rep'] + 1} | {r['engine']} | {r['seconds']:.1f} | {r['cpu_seconds']:.1f} | "
                         f"{r['loadavg'][0]:.1f} | {r['peak_mib']:.0f} |")
        med = {}
        for e in sorted({r["engine"] for r in runs}, key=ENGINES.index):
            med[e] = (statistics.median(r["cpu_seconds"] for r in runs if r["engine"] == e),
                      statistics.median(r["seconds"] for r in runs if r["engine"] == e))
        pairs = zip([r for r in runs if r["engine"] == "base"], [r for r in runs if r["engine"] == "new"], strict=True)
        ratios = [a["cpu_seconds"] / b["cpu_seconds"] for a, b in pairs]
        ag, q = cmp["agreement"], cmp["quality"]
        lines += ["", f"**Speed-up: {med['base'][0] / med['new'][0]:.2f}x in CPU time per view** (median "
                  f"{med['base'][0]:.1f} s -> {med['new'][0]:.1f} s; pairwise ratios "
                  f"{', '.join(f'{x:.2f}' for x in ratios)}); wall time {med['base'][1]:.1f} s -> "
                  f"{med['new'][1]:.1f} s "
                  f"({med['base'][1] / med['new'][1]:.2f}x). The issue's target, 5x, is not reached: the profile "
                  "below shows the floors (the counted convolution FLOPs at the measured matmul peak, and the "
                  "network's own convolutions each timed alone at this library's speed) and where the remaining "
                  "time is.", "",
                  f"Same depth maps: relative depth difference max {ag['max_rel_depth']:.1e}, median "
                  f"{ag['median_rel_depth']:.1e}, {100 * ag['share_rel_below_1e-4']:.2f} % of pixels within 1e-4; "
                  f"confidence difference max {ag['max_abs_confidence']:.1e}. Against the ground truth: abs_rel "
                  f"{q['base']['abs_rel']:.4f} (baseline) vs {q['new']['abs_rel']:.4f} (new), within 1 %: "
                  f"{q['base']['within_1']:.4f} vs {q['new']['within_1']:.4f}. Stated tolerance (tested by "
                  "`tests/test_fast_sweep.py`): logits within 1e-5 of the reference engine on random-weight "
                  "models, depth within 1e-5 relative; on the shipped model here, all but a few pixels agree "
                  "within 1e-4, the others are pixels whose two best planes tie within float rounding (the "
                  "confidence differs by at most the figure above) and so pick the other plane.", ""]
        if "new_bf16" in med:
            a16 = cmp["agreement_bf16"]
            bases = [r for r in runs if r["engine"] == "base"]
            ratios16 = [a["cpu_seconds"] / b["cpu_seconds"]
                        for a, b in zip(bases, [r for r in runs if r["engine"] == "new_bf16"], strict=True)]
            native = cmp["machine"].get("native_bf16", True)
            lines += [("**bf16 (what `precision=auto` picks on this CPU, which has native bf16): " if native else
                       "**bf16 (this CPU has no native bf16, so `precision=auto` picks fp32 here): ") +
                      f"{med['base'][0] / med['new_bf16'][0]:.2f}x in CPU time per view against the fp32 baseline** "
                      f"(median {med['base'][0]:.1f} s -> {med['new_bf16'][0]:.1f} s; pairwise "
                      f"{', '.join(f'{x:.2f}' for x in ratios16)}; "
                      f"{med['new'][0] / med['new_bf16'][0]:.2f}x over the new engine in fp32). Against the fp32 "
                      f"maps: median relative depth difference {a16['median_rel_depth']:.1e}, "
                      f"{100 * a16['share_rel_below_1e-2']:.1f} % of pixels within 1 %, confidence within "
                      f"{a16['max_abs_confidence']:.3f}; against the ground truth abs_rel "
                      f"{q['new_bf16']['abs_rel']:.4f}, within 1 % {q['new_bf16']['within_1']:.4f} (fp32: "
                      f"{q['new']['abs_rel']:.4f}, {q['new']['within_1']:.4f}).", ""]
    if prof:
        m = prof["machine"]
        pk = prof["peak"]
        n = prof["planes"]
        b16 = "new_bf16" in prof
        lines += [f"## Profile: where a view's time goes (320x256, {prof['views'] - 1} sources, fp32, "
                  f"{prof['threads']} thread(s))", "",
                  f"Machine: {_cpu_name(m)}, {m['cores']} cores, load average (1 min) {m['loadavg'][0]:.1f}. "
                  f"Command: `benchmarks/depth_benchmark.py --profile`. The first {n} planes of a sweep "
                  f"({n // 8} blocks; every stage's cost per plane is constant along a streaming sweep), CPU ms "
                  "per plane; the feature net per view. Peak of this machine, timed in the same run: matmul "
                  f"2048^3 {pk['matmul_gflops']:.0f} GFLOP/s, conv 64->64 3x3 NHWC {pk['conv_gflops']:.0f} "
                  f"GFLOP/s (again at the end: {prof['peak_after']['matmul_gflops']:.0f} / "
                  f"{prof['peak_after']['conv_gflops']:.0f}); memory copy {pk.get('copy_gbs', 0):.1f} GB/s "
                  "(read + write).", "",
                  "| stage | baseline ms | new ms | baseline GFLOP/s | new GFLOP/s |"
                  + (" new bf16 ms |" if b16 else ""),
                  "|---|---|---|---|---|" + ("---|" if b16 else "")]
        for name in PROFILE_SECTIONS:
            vals = []
            for e in ("base", "new") + (("new_bf16",) if b16 else ()):
                if name == "feature net (per view)":
                    vals.append(1e3 * prof[e]["feature_cpu_seconds"])
                else:
                    vals.append(1e3 * prof[e]["sections"].get(name, 0.0) / n)
            gf = []
            for e, v in zip(("base", "new"), vals[:2], strict=True):
                fl = prof[e + "_flops"].get(name, 0) / 8  # counted over 8 planes
                rate = fl / (v / 1e3) / 1e9 if v else 0.0
                gf.append(f"{rate:.0f}" if rate >= 1 and name != "feature net (per view)" else "")
            lines.append(f"| {name} | {vals[0]:.1f} | {vals[1]:.1f} | {gf[0]} | {gf[1]} |"
                         + (f" {vals[2]:.1f} |" if b16 else ""))
        tot = {e: 1e3 * prof[e]["cpu_seconds"] / n for e in ("base", "new") + (("new_bf16",) if b16 else ())}
        named = {e: sum(1e3 * prof[e]["sections"].get(s, 0.0) / n for s in PROFILE_SECTIONS[1:]) for e in tot}
        lines.append(f"| outside the named stages (sweep loop, bookkeeping) | {tot['base'] - named['base']:.1f} | "
                     f"{tot['new'] - named['new']:.1f} | | |"
                     + (f" {tot['new_bf16'] - named['new_bf16']:.1f} |" if b16 else ""))
        lines.append(f"| **total per plane** | **{tot['base']:.1f}** | **{tot['new']:.1f}** | | |"
                     + (f" **{tot['new_bf16']:.1f}** |" if b16 else ""))
        rec = {}
        for e in ("base", "new"):
            t = sum(prof[e]["sections"].get(s, 0.0) for s in RECURRENT) / n
            f = sum(prof[e + "_flops"].get(s, 0) for s in RECURRENT) / 8
            rec[e] = (f / 1e9, f / t / 1e9 if t else 0.0)
        allf = {e: sum(prof[e + "_flops"].values()) / 8 / 1e9 for e in ("base", "new")}
        # The machine's peak: the best of the large matmul and the large convolution, before and after (the
        # first timing of a run can be low while the clock ramps up).
        peak = max(pk["matmul_gflops"], pk["conv_gflops"], prof["peak_after"]["matmul_gflops"],
                   prof["peak_after"]["conv_gflops"])
        # Per-plane times of whole views (the side-by-side, when it ran with the same threads and views): the
        # profile's first planes also pay the first touch of the sweep's memory, which a whole view amortises.
        same = cmp and cmp["threads"] == prof["threads"] and cmp["views"] == prof["views"]
        if same:
            per_plane = {e: 1e3 * statistics.median(r["cpu_seconds"] for r in cmp["runs"] if r["engine"] == e)
                         / cmp["D"] for e in ("base", "new")}
            source = f"a whole view of the side-by-side above (D = {cmp['D']})"
        else:
            per_plane, source = {"base": tot["base"], "new": tot["new"]}, "the profile's planes"
        lines += ["", f"Recurrent part (cell 0 input gates, the five cells, U-Net glue): {rec['new'][0]:.2f} GFLOP per "
                  f"plane; achieved {rec['base'][1]:.0f} GFLOP/s (baseline) and {rec['new'][1]:.0f} GFLOP/s (new) = "
                  f"{100 * rec['base'][1] / peak:.0f} % and {100 * rec['new'][1] / peak:.0f} % "
                  f"of the machine's measured peak ({peak:.0f} GFLOP/s, the best of the large matmul and "
                  f"convolution above). The whole plane: {allf['new']:.2f} GFLOP counted "
                  f"(convolutions and matmuls; the elementwise work of warping, cost maps and gates is not counted) "
                  f"-> {allf['new'] / (tot['new'] / 1e3):.0f} GFLOP/s overall (new). Dispatch and Python cost per "
                  f"plane, measured as the same sweep at 16x16 where the kernels are negligible: "
                  f"{prof['base_tiny_plane_ms']:.1f} ms (baseline), {prof['new_tiny_plane_ms']:.1f} ms (new).", "",
                  f"Per plane in {source}: baseline {per_plane['base']:.0f} ms, new {per_plane['new']:.0f} ms "
                  f"(the profile's first {n} planes: {tot['base']:.0f} and {tot['new']:.0f} ms, which include the "
                  "first touch of the sweep's memory). The floors below are against these figures.", "",
                  f"Floor at this peak: {allf['new']:.2f} GFLOP per plane at {peak:.0f} GFLOP/s is "
                  f"{1e3 * allf['new'] / peak:.0f} ms per plane, so even a perfect engine would be at most "
                  f"{per_plane['base'] / (1e3 * allf['new'] / peak):.1f}x faster than the baseline's "
                  f"{per_plane['base']:.0f} ms per plane on this machine.", ""]
        if "conv_floor" in prof:
            cf = prof["conv_floor"]
            room = per_plane["base"] / cf["ms_per_plane"]
            verdict = (f"5x ({per_plane['base'] / 5:.0f} ms per plane) lies below this floor: it is out of reach on "
                       "this machine for any engine built on this library's convolutions, even one whose every "
                       "other stage took no time" if room < 5 else
                       f"5x ({per_plane['base'] / 5:.0f} ms per plane) lies above this floor")
            lines += [f"Floor of the library's convolutions: every convolution of the new engine's sweep "
                      f"({cf['convs_per_plane']:.1f} calls per plane: their shapes, memory formats and weights) "
                      "recorded during a sweep, then each timed alone in a loop (best of 5, CPU time): "
                      f"**{cf['ms_per_plane']:.0f} ms per plane** for {cf['gflop_per_plane']:.2f} GFLOP "
                      f"({cf['gflops']:.0f} GFLOP/s, {100 * cf['gflops'] / peak:.0f} % of the peak: the two "
                      "slowest have few output channels per input, 4 and 80 outputs over 32 inputs, see the table). "
                      "With everything else free (warping, cost maps, the LSTM updates, the attention's elementwise "
                      f"work), a view could be at most **{room:.1f}x** faster than the baseline; {verdict}. The new "
                      f"engine stands at {per_plane['new']:.0f} ms per plane, "
                      f"{per_plane['new'] / cf['ms_per_plane']:.2f}x its floor (the other "
                      f"{per_plane['new'] - cf['ms_per_plane']:.0f} ms: the memory-bound stages and the pointwise "
                      "work).", "",
                      "| convolution (input -> weight) | calls per plane | ms per call alone | GFLOP/s |",
                      "|---|---|---|---|"]
            for r in cf["shapes"][:8]:
                lines.append(f"| {'x'.join(map(str, r['input']))} -> {'x'.join(map(str, r['weight']))} | "
                             f"{r['calls'] / n:.3g} | {r['ms']:.1f} | {r['gflops']:.0f} |")
            lines.append("")
    if prof and "new_refs2_ms_per_plane" in prof:
        lines += [f"Batching references: one reference per sweep {prof['new_refs1_ms_per_plane']:.1f} ms per plane, "
                  "two "
                  f"references through one sweep {prof['new_refs2_ms_per_plane']:.1f} ms per plane and view (CPU).", ""]
    if prof and "new_compiled" in prof:
        c = prof["new_compiled"]
        lines += [f"With `InferenceOptions(compile=True)` (torch.compile, inductor, of the warping + cost maps and "
                  f"the LSTM updates): {c['ms_per_plane']:.1f} ms per plane after {c['compile_seconds']:.0f} s of "
                  f"compilation (once per image size and process); compiled: {c['compiled']}.", ""]
    if scale:
        m = scale["machine"]
        lines += [f"## Scale: image size and D (new engine, fp32, {scale['views'] - 1} sources, {scale['threads']} "
                  "thread(s))", "",
                  f"Machine: {_cpu_name(m)}, load average (1 min) {m['loadavg'][0]:.1f}. CPU s / view = feature net of "
                  "the view + D x the per-plane cost. Rows marked 'prefix' time the first planes of the sweep "
                  "and scale by D (the per-plane cost is constant in a streaming sweep; the full rows show it); "
                  "their peak memory is that of the prefix run, which is the full run's: nothing grows with D.",
                  "", "| size | D | planes run | CPU s / view | ms / plane | peak MiB | added MiB |",
                  "|---|---|---|---|---|---|---|"]
        for r in scale["rows"]:
            lines.append(f"| {r['size']} | {r['D']} | {r['planes_run']}{'' if r['full'] else ' (prefix)'} | "
                         f"{r['cpu_s_per_view']:.1f} | {r['ms_per_plane']:.1f} | {r['peak_mib']:.0f} | "
                         f"{r['added_mib']:.0f} |")
        lines += ["", "![CPU seconds per view against D](images/benchmark_scale.svg)", ""]
        fulls = [r for r in scale["rows"] if r["full"] and r["size"] == "160x128"]
        if fulls:
            lo, hi = min(r["peak_mib"] for r in fulls), max(r["peak_mib"] for r in fulls)
            lines += [f"Peak memory against D, full runs at 160x128: {lo:.0f} to {hi:.0f} MiB for D = 64 to 512 "
                      "(flat: the probability volume is never stored).", ""]
    levers = DATA / "levers.md"  # the levers tried and their stage measurements (written by hand)
    if levers.exists():
        lines += levers.read_text().rstrip("\n").split("\n") + [""]
    lines += [
        "## Reduced precision (bf16 autocast on CPU; fp16/bf16 on CUDA)", "",
        "The fast engine also runs bf16/fp16 autocast (its warping coordinates stay fp32). Stated tolerance",
        "against fp32, checked with the shipped model by",
        "`tests/test_shipped_model.py::test_bf16_depth_stays_within_the_stated_tolerance_of_fp32`:",
        "confidence within 0.02 everywhere, median relative depth difference below 0.1 %, at least 75 % of",
        "the pixels within 1 % (the others are pixels whose two best planes are nearly tied and flip), and",
        "the mean relative error against the ground truth within 5 % of the fp32 one (+ 0.01).", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", type=Path, default=None, help="checkout of the baseline commit (for --profile/--compare)")
    ap.add_argument("--profile", action="store_true", help="stage profile of the baseline and the new engine")
    ap.add_argument("--compare", action="store_true", help="side-by-side whole views, A B A B")
    ap.add_argument("--scale", action="store_true", help="the scale table over image size and D")
    ap.add_argument("--out", type=Path, default=None, help="Markdown file to render all results into")
    ap.add_argument("--views", type=int, default=5, help="views per reference (reference + sources)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads in every run")
    ap.add_argument("--reps", type=int, default=2, help="A B repetitions of --compare")
    ap.add_argument("--compare-depth", type=int, default=192)
    ap.add_argument("--profile-planes", type=int, default=16)
    ap.add_argument("--bf16", action="store_true",
                    help="--compare and --profile also run the new engine in bf16 (for CPUs with native bf16)")
    ap.add_argument("--compiled", action="store_true", help="--profile also times InferenceOptions(compile=True)")
    ap.add_argument("--pause-pid-file", type=Path, default=None,
                    help="pause the process of this pid file (SIGSTOP/SIGCONT) during each A B pair and each mode")
    ap.add_argument("--scale-planes", type=int, default=16, help="planes timed per prefix row of --scale")
    ap.add_argument("--checkpoint", type=Path, default=CHECKPOINT,
                    help="weights of every run (default: the shipped ones; --base needs weights its network loads, "
                         "e.g. `git show 733e82a:mvs/weights/nr2net.pt > old.pt`)")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        spec = json.loads(args.one)
        print(json.dumps(run_peak(spec) if spec.get("mode") == "peak" else run_view(spec)))
        return
    DATA.mkdir(parents=True, exist_ok=True)
    for flag, fn, name in ((args.profile, do_profile, "profile"), (args.compare, do_compare, "compare"),
                           (args.scale, do_scale, "scale")):
        if flag:
            with contextlib.nullcontext() if name == "compare" else paused(args.pause_pid_file):
                result = fn(args)
            (DATA / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    scale = DATA / "scale.json"
    if scale.exists():
        _svg_plot(json.loads(scale.read_text())["rows"], ROOT / "docs" / "images" / "benchmark_scale.svg")
    text = render()
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
