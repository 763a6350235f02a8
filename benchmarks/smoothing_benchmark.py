"""Smoothing benchmark: seconds a view of the edge-aware smoothing (:func:`mvs.smoothing.smooth_index`, the
defaults) at the yardstick's 320x256 and at the service's default 640x512, one thread.

Inputs are the network's swept maps of the yardstick's scenes (``scripts/smoothing_grid.py --cache``: the refined
plane index and the probability mass of reference view 0 of each scene, the shipped weights, D = 192); the
640x512 case is each of them resized by 2 (bilinear index and mass, the image by pixel repetition), which keeps
the structure of real maps at four times the pixels. Reported: the median and the slowest of the scenes. Run
with nothing else on the machine:

    .venv/bin/python benchmarks/smoothing_benchmark.py --cache data_cache/logits_eval_shipped_d192 \\
        --out docs/benchmarks_smoothing.md
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

from mvs.inference import OnlineWTA
from mvs.smoothing import SmoothingOptions, smooth_index


def maps(path: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(1, H, W) refined index, (1, H, W) mass, (1, H, W, 3) image of one cached sweep."""
    with np.load(path) as z:
        wta = OnlineWTA.over(torch.from_numpy(z["logits"])[None], 8, 2)
        return wta.refined_index(), wta.mass(), torch.from_numpy(z["image"])[None]


def doubled(index: torch.Tensor, mass: torch.Tensor, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
    up = lambda t: F.interpolate(t[:, None].double(), scale_factor=2, mode="bilinear", align_corners=False)[:, 0]  # noqa: E731
    return up(index), up(mass), image.repeat_interleave(2, dim=1).repeat_interleave(2, dim=2)


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        return platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    files = sorted(args.cache.glob("*.npz"))
    if not files:
        ap.error(f"{args.cache}: no cached sweep (*.npz); run scripts/smoothing_grid.py --cache there first")
    options = SmoothingOptions()
    rows = []
    for label, grow in (("320x256", False), ("640x512", True)):
        seconds = []
        for f in files:
            inputs = maps(f)
            if grow:
                inputs = doubled(*inputs)
            smooth_index(*inputs, options)  # warm-up
            start = time.perf_counter()
            smooth_index(*inputs, options)
            seconds.append(time.perf_counter() - start)
        rows.append(f"| {label} | {len(files)} | {statistics.median(seconds):.2f} | {max(seconds):.2f} |")
    lines = [
        "# Edge-aware smoothing: seconds a view",
        "",
        f"`{' '.join(['python', 'benchmarks/smoothing_benchmark.py', '--cache', str(args.cache)])}`, "
        f"{cpu_name()}, torch {torch.__version__}, one thread, the defaults "
        f"(lambda {options.lam}, sigma {options.sigma}, min confidence {options.min_confidence}, at most "
        f"{options.max_iterations} iterations a level, tolerance {options.tolerance}).",
        "",
        "| size | views | median s | slowest s |",
        "|---|---|---|---|",
        *rows,
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
