"""Seconds and peak memory per view on a GPU (or, for the dry run, the CPU), per precision.

Run by ``benchmarks/gpu_check.sh``. The paper's figure (Table 5, RTX 2080 Ti, 800x576 input and output,
N = 7 views): 16.65 s and 3.4 GB per view. Views per reference = 1 reference + (views - 1) sources.

    python benchmarks/gpu_benchmark.py --device cuda --size 800x576 --depth 256 --views 7 \\
        --precisions fp32,bf16,fp16 --out gpu.json --markdown gpu.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

PAPER_SECONDS = 16.65
PAPER_GB = 3.4


def measure(device: str, width: int, height: int, depth: int, views: int, precision: str) -> dict:
    """One warm-up view (D = one block) and one timed view on a synthetic scene."""
    import torch

    from mvs.inference import DepthEstimator, InferenceOptions
    from mvs.model.checkpoint import load_model
    from mvs.synth import generate_sample

    model = load_model()[0].eval()
    sample = generate_sample(3_000_000, kind="object", views=views, size=(width, height))
    order = [0] + [s for s, _ in sample.pairs[0]][: views - 1]
    opts = {"num_src": views - 1, "precision": precision, "device": device}
    warm = DepthEstimator(model, InferenceOptions(num_depth=model.cfg.block_size, **opts))
    est = DepthEstimator(model, InferenceOptions(num_depth=depth, **opts))
    for e in (warm, est):
        for v in order:
            e.add_view(v, sample.images[v], sample.cameras[v])
    warm.estimate(0, order[1:])
    del warm
    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    result = est.estimate(0, order[1:])  # features of all views are computed inside, on first use
    if cuda:
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    if cuda:
        peak_gb = torch.cuda.max_memory_allocated() / 1e9
        reserved_gb = torch.cuda.max_memory_reserved() / 1e9
    else:
        peak_gb = reserved_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9
    from mvs.metrics.scores import depth_scores

    scores = depth_scores(result.depth, sample.gt_depths[0]).figures()
    return {"precision": precision, "engine_precision": est.precision, "fast_engine": est._fast is not None,
            "seconds": seconds, "peak_gb": peak_gb, "reserved_gb": reserved_gb, "abs_rel": scores["abs_rel"],
            "within_1": scores["within_1"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--size", default="800x576", help="WxH")
    ap.add_argument("--depth", type=int, default=256)
    ap.add_argument("--views", type=int, default=7, help="views per reference, the reference included")
    ap.add_argument("--precisions", default="fp32,bf16,fp16")
    ap.add_argument("--out", type=Path, required=True, help="JSON results")
    ap.add_argument("--markdown", type=Path, default=None, help="a Markdown table of the results")
    args = ap.parse_args()
    import torch

    width, height = (int(x) for x in args.size.lower().split("x"))
    rows = [measure(args.device, width, height, args.depth, args.views, p) for p in args.precisions.split(",")]
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    report = {"device": args.device, "device_name": name, "torch": torch.__version__, "size": args.size,
              "D": args.depth, "views": args.views, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "loadavg": os.getloadavg(), "paper": {"seconds": PAPER_SECONDS, "gb": PAPER_GB}, "rows": rows}
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    lines = [f"GPU check: {name} ({args.device}), torch {torch.__version__}, {args.size}, D = {args.depth}, "
             f"{args.views} views per reference; {report['date']}.", "",
             "| precision | engine | s / view | x paper's 16.65 s | peak GB (allocated) | reserved GB | abs_rel |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['precision']} | {'fast' if r['fast_engine'] else 'reference'} | {r['seconds']:.2f} | "
                     f"{PAPER_SECONDS / r['seconds']:.1f}x | {r['peak_gb']:.2f} | {r['reserved_gb']:.2f} | "
                     f"{r['abs_rel']:.4f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.markdown:
        args.markdown.write_text(text)


if __name__ == "__main__":
    main()
