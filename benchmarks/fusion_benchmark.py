"""Fusion benchmark: seconds and peak memory of ``fuse_depth_dir`` for 49 views at 400x300 and 800x600.

The scenes are synthetic (:func:`mvs.synth.generate_scene`, kind ``object``, 49 views, seed 7) so the depth
maps are exact. Two inputs per scene:

- ``exact``: the ground-truth depth maps, no confidence (1.0 everywhere);
- ``corrupted``: the same with 30 % of the valid pixels of every view replaced by a depth drawn uniformly in
  the view's depth range, confidence still 1.0 (so the filtering is purely geometric).

Each (size, input, mode) runs in a fresh subprocess, so its peak resident memory (``VmHWM``) is its own;
"added" is that peak minus the resident memory just before fusion started (depth maps not yet read). Quality
figures are from :func:`mvs.metrics.compute_metrics` against the scene's ``gt_points.ply`` (default tau).
Run:

    .venv/bin/python benchmarks/fusion_benchmark.py --out docs/benchmarks_fusion.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

SIZES = ((400, 300), (800, 600))
VIEWS = 49
SEED = 7
CORRUPTED_SHARE = 0.30
INPUTS = ("exact", "corrupted")
MODES = ("nr2", "d2hc", "fixed")


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_mib() -> float:
    """Peak resident memory of this process image (VmHWM: unlike ru_maxrss it does not inherit the parent's)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def prepare(work: Path, size: tuple[int, int]) -> Path:
    """Generate the scene of ``size`` (cached in ``work``) and its two depth inputs; returns the scene folder."""
    import numpy as np

    from mvs.io.cams import read_cam
    from mvs.io.pfm import read_pfm, write_pfm
    from mvs.synth import generate_scene

    scene = work / f"scene_{size[0]}x{size[1]}"
    if not (scene / "gt_points.ply").is_file():
        start = time.perf_counter()
        generate_scene(scene, seed=SEED, kind="object", views=VIEWS, size=size, overwrite=True)
        sys.stderr.write(f"generated {scene} in {time.perf_counter() - start:.0f} s\n")
    rng = np.random.default_rng(SEED)
    for name in INPUTS:
        depths = scene.parent / f"{scene.name}_{name}" / "depths"
        if depths.is_dir() and len(list(depths.glob("*.pfm"))) == VIEWS:
            continue
        depths.mkdir(parents=True, exist_ok=True)
        for gt in sorted((scene / "gt_depths").glob("*.pfm")):
            depth = read_pfm(gt)
            if name == "corrupted":
                cam = read_cam(scene / "cams" / f"{gt.stem}_cam.txt")
                bad = (rng.random(depth.shape) < CORRUPTED_SHARE) & (depth > 0)
                noise = rng.uniform(cam.depth_min, cam.depth_max, size=depth.shape).astype(np.float32)
                depth = np.where(bad, noise, depth)
            write_pfm(depths / gt.name, depth)
    return scene


def run_one(scene_dir: str, input_dir: str, out_dir: str, mode: str, threads: int) -> dict:
    """Inside the subprocess: fuse once, then measure the cloud."""
    import torch

    torch.set_num_threads(threads)
    from mvs.fusion import FusionParams, fuse_depth_dir
    from mvs.metrics import compute_metrics
    from mvs.scene import load_scene

    scene = load_scene(scene_dir)
    before = rss_mib()
    report = fuse_depth_dir(scene, input_dir, out_dir, FusionParams(mode=mode, device="cpu"))
    peak = peak_mib()
    start = time.perf_counter()
    metrics = compute_metrics(scene, out_dir, report, depth_dir=input_dir)
    metric_seconds = time.perf_counter() - start
    points = metrics.points
    return {
        "seconds": report.seconds,
        "view_seconds": sum(v.seconds for v in report.views.values()) / len(report.views),
        "points": report.points,
        "kept_share": sum(v.kept_share for v in report.views.values()) / len(report.views),
        "peak_mib": peak,
        "added_mib": peak - before,
        "metric_seconds": metric_seconds,
        "precision": points.precision if points else None,
        "recall": points.recall if points else None,
        "fscore": points.fscore if points else None,
        "tau": points.tau if points else None,
    }


def machine() -> str:
    import torch

    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} logical cores visible, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, torch {torch.__version__}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/nr2_fusion_benchmark"), help="Scratch folder.")
    parser.add_argument("--out", type=Path, default=None, help="Markdown report to write.")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (see the note in the report).")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one is not None:
        sys.stdout.write(json.dumps(run_one(**json.loads(args.one))) + "\n")
        return

    args.work.mkdir(parents=True, exist_ok=True)
    runs = [(size, name, mode, args.threads) for size in SIZES for name in INPUTS for mode in MODES]
    runs += [(size, "exact", "nr2", 2) for size in SIZES if args.threads != 2]  # the other thread count
    rows = []
    for size, name, mode, threads in runs:
        scene = prepare(args.work, size)
        out = args.work / f"out_{size[0]}x{size[1]}_{name}_{mode}"
        shutil.rmtree(out, ignore_errors=True)
        job = {
            "scene_dir": str(scene),
            "input_dir": str(scene.parent / f"{scene.name}_{name}"),
            "out_dir": str(out),
            "mode": mode,
            "threads": threads,
        }
        load = os.getloadavg()[0]
        cmd = [sys.executable, __file__, "--one", json.dumps(job)]
        res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        rows.append({"size": size, "input": name, "mode": mode, "threads": threads, "load": load, **res})
        sys.stderr.write(
            f"{size[0]}x{size[1]} {name:9s} {mode:5s} {threads} thread(s), load {load:.1f}: {res['seconds']:6.1f} s "
            f"({res['view_seconds']:.2f} s/view), {res['points']} points, peak {res['peak_mib']:.0f} MiB, "
            f"P {res['precision']:.4f} R {res['recall']:.4f}\n"
        )
        shutil.rmtree(out, ignore_errors=True)

    lines = [
        "# Fusion benchmark",
        "",
        f"Machine: {machine()}. The machine was shared with other work while this ran; the load column is the "
        "1-minute load average when each run started (2 cores: a load above 2 means the runs competed for the "
        "CPU), so the timings are upper bounds. With the cores busy, 2 torch threads were much slower than 1 "
        "(OpenMP threads wait for each other on every operation), hence 1 thread by default and the extra "
        "2-thread rows.",
        "",
        f"Scenes: `mvs.synth.generate_scene(kind='object', seed={SEED}, views={VIEWS})`; fusion settings: the "
        "defaults of `mvs.fusion.FusionParams` (10 source views, CPU) with the mode shown. `exact` fuses the "
        f"ground-truth depth maps; `corrupted` replaces {CORRUPTED_SHARE:.0%} of each view's valid pixels by "
        "random depths in the view's range (confidence 1.0 everywhere, so filtering is geometric only).",
        "",
        "Seconds are wall time of `fuse_depth_dir` (reading the 49 depth maps and images, fusing, writing "
        "points.ply); s/view is the fusion of one reference view alone. Peak is the process's peak resident "
        "memory, added the part of it fusion needed. Precision/recall/F are against `gt_points.ply` at the "
        "default tau (0.5 % of its bounding-box diagonal), measured by `compute_metrics` (whose own time is "
        "the last column).",
        "",
        "| size | input | mode | threads | load | seconds | s/view | points | kept | peak MiB | added MiB "
        "| precision | recall | F | metrics s |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['size'][0]}x{r['size'][1]} | {r['input']} | {r['mode']} | {r['threads']} | {r['load']:.1f} "
            f"| {r['seconds']:.1f} | "
            f"{r['view_seconds']:.2f} | {r['points']:,} | {100 * r['kept_share']:.1f} % | {r['peak_mib']:.0f} | "
            f"{r['added_mib']:.0f} | {r['precision']:.4f} | {r['recall']:.4f} | {r['fscore']:.4f} | "
            f"{r['metric_seconds']:.1f} |"
        )
    lines += ["", f"Regenerate: `.venv/bin/python benchmarks/fusion_benchmark.py --out {args.out or 'FILE'}`.", ""]
    text = "\n".join(lines)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
