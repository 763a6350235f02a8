"""Depth-engine benchmark: seconds per view and peak memory over a grid of (H x W, D) and precisions.

Each configuration runs in a fresh subprocess so its peak resident memory (ru_maxrss) is its own; the
"added" column is the peak minus the resident memory just before the first view (model loaded, images
registered), i.e. what inference itself needs. Run:

    .venv/bin/python benchmarks/depth_benchmark.py --out docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

GRID = [((160, 128), (128, 512)), ((320, 256), (128,))]
PRECISIONS = ("fp32", "bf16")


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_one(width: int, height: int, num_depth: int, precision: str, views: int, checkpoint: str | None) -> dict:
    """Inside the subprocess: time one reference view with ``views - 1`` sources."""
    import numpy as np
    import torch

    from mvs.inference import DepthEstimator, InferenceOptions
    from mvs.io.cams import Camera
    from mvs.model import NR2Config, build_model
    from mvs.model.checkpoint import load_model

    torch.manual_seed(0)
    model = load_model(checkpoint)[0] if checkpoint else build_model(NR2Config())
    f = 1.2 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])

    def cam(tx: float) -> Camera:
        E = np.eye(4)
        E[0, 3] = tx
        return Camera(K=K, cam_T_world=E, depth_min=1.0, depth_max=6.0)

    est = DepthEstimator(model, InferenceOptions(num_depth=num_depth, num_src=views - 1, precision=precision,
                                                 device="cpu"))
    rng = np.random.default_rng(0)
    for v in range(views):
        est.add_view(v, rng.integers(0, 255, (height, width, 3), dtype=np.uint8), cam(0.1 * v))
    for v in range(views):
        est.features(v)
    warm = DepthEstimator(model, InferenceOptions(num_depth=8, num_src=views - 1, precision=precision, device="cpu"))
    for v in range(views):
        warm.add_view(v, est._images[v], est.camera(v))
    warm.estimate(0, list(range(1, views)))  # one-off kernel selection, not part of the timing
    del warm
    before = rss_mib()
    start, cpu_start = time.perf_counter(), time.process_time()
    est.estimate(0, list(range(1, views)))
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"seconds": seconds, "cpu_seconds": cpu, "peak_mib": peak, "added_mib": peak - before}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=None, help="Markdown file to write (e.g. docs/benchmarks.md).")
    ap.add_argument("--views", type=int, default=5, help="Views per reference (reference + sources).")
    ap.add_argument("--checkpoint", default=None, help="Checkpoint (default: a freshly initialised network).")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        w, h, d, p = args.one.split(",")
        print(json.dumps(run_one(int(w), int(h), int(d), p, args.views, args.checkpoint)))
        return
    import torch

    rows = []
    for (w, h), depths in GRID:
        for d in depths:
            for p in PRECISIONS:
                cmd = [sys.executable, __file__, "--one", f"{w},{h},{d},{p}", "--views", str(args.views)]
                if args.checkpoint:
                    cmd += ["--checkpoint", args.checkpoint]
                res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
                rows.append({"size": f"{w}x{h}", "D": d, "precision": p, **res})
                print(f"{w}x{h} D={d:4d} {p}: {res['seconds']:7.2f} s/view ({res['cpu_seconds']:7.2f} s CPU)  "
                      f"peak {res['peak_mib']:7.0f} MiB "
                      f"(+{res['added_mib']:.0f} MiB)", flush=True)
    cpu = "unknown"
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    lines = [
        "# Depth-engine benchmark",
        "",
        f"Machine: {cpu}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"Python {platform.python_version()}; {args.views} views per reference (1 + {args.views - 1} sources); "
        f"date {time.strftime('%Y-%m-%d')}.",
        "Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/depth_benchmark.py --out docs/benchmarks.md`",
        "(one thread: on a 2-core machine shared with other work, two OpenMP threads that lose their core to",
        "another process make every parallel region wait; measured here, that made a view 30x slower).",
        "s / view = wall time of one reference view; CPU s = process CPU time of it (all threads), which is",
        "less sensitive to other load on a shared machine. Peak = peak resident memory of the process",
        "(ru_maxrss); added = peak minus the resident memory just before the view (network and cached image",
        "features already in memory).",
        "",
        "| size | D | precision | s / view | CPU s / view | peak MiB | added MiB |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {r['size']} | {r['D']} | {r['precision']} | {r['seconds']:.2f} | {r['cpu_seconds']:.2f} | "
              f"{r['peak_mib']:.0f} | {r['added_mib']:.0f} |" for r in rows]
    lines += ["", "## Peak memory against D (flat: the probability volume is never stored)", ""]
    for size in sorted({r["size"] for r in rows}):
        for p in PRECISIONS:
            sel = {r["D"]: r for r in rows if r["size"] == size and r["precision"] == p}
            if 128 in sel and 512 in sel:
                a, b = sel[128]["peak_mib"], sel[512]["peak_mib"]
                lines.append(f"- {size} {p}: peak {a:.0f} MiB at D=128, {b:.0f} MiB at D=512 "
                             f"({100 * (b - a) / a:+.1f} %); added {sel[128]['added_mib']:.0f} vs "
                             f"{sel[512]['added_mib']:.0f} MiB")
    lines += [
        "",
        "## Reduced precision (bf16 autocast on CPU; fp16/bf16 on CUDA)",
        "",
        "Stated tolerance against fp32, checked with the shipped model by",
        "`tests/test_shipped_model.py::test_bf16_depth_stays_within_the_stated_tolerance_of_fp32`: confidence",
        "within 0.02 everywhere, median relative depth difference below 0.1 %, at least 75 % of the pixels within",
        "1 % (the others are pixels whose two best planes are nearly tied and flip), and the mean relative",
        "error against the ground truth within 5 % of the fp32 one (+ 0.01).",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
