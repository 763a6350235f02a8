"""Calibrate the fusion on held-out scenes, then apply the chosen settings to another scene (issue 9).

Reconstructs each calibration scene once (`nr2 reconstruct`, the service's defaults but --num-depth), fuses
its depth maps with every setting of a grid and scores the clouds against the scene's gt_points.ply
(precision / recall / F at the default tau). The setting with the highest mean recall among those whose mean
precision is at least --min-precision is then applied to the --target scene (never part of the grid's
choice), whose figures are the honest ones.

Usage:
    python scripts/fusion_grid.py --calib out/fusion_calib --seeds 2100000 2100001 2100002 2100003 \
        --target out/demo/scene --num-depth 64 [--json docs/eval/fusion_calibration.json] [--checkpoint CK] [--fine]
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import tempfile
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from mvs.fusion.dynamic import FusionParams
from mvs.fusion.scene_fusion import fuse_depth_dir
from mvs.io.ply import read_ply
from mvs.metrics.points import point_errors
from mvs.scene import load_scene

NR2 = str(Path(sys.executable).with_name("nr2"))


def grid(fine: bool = False) -> list[FusionParams]:
    """The settings tried: the paper's dynamic fusion around its thresholds, D2HC's, MVSNet's fixed one; with
    ``fine``, also a finer one-view ``fixed`` grid (depth, reprojection and confidence thresholds)."""
    base = FusionParams(device="cpu")
    out = [replace(base, mode="nr2", tau0=t, eps_per_mu=e, eta_per_mu=h)
           for t, e, h in itertools.product((0.6, 0.3, 0.15, 0.05), (0.25, 0.5), (1 / 1300, 2 / 1300, 4 / 1300))]
    out += [replace(base, mode="d2hc", d2hc_prob=p) for p in (0.35, 0.2, 0.1, 0.05)]
    out += [replace(base, mode="fixed", fixed_rel_depth=r, fixed_reproj_px=px, fixed_min_views=v, fixed_prob=p)
            for r, px, v, p in itertools.product((0.003, 0.005, 0.01), (0.5, 1.0, 2.0), (1, 2, 3), (0.0, 0.1, 0.3))]
    if fine:
        seen = {tuple(label(p).items()) for p in out}
        for r, px, p in itertools.product((0.003, 0.004, 0.005, 0.007, 0.01), (0.75, 1.0, 1.5, 2.0),
                                          (0.2, 0.3, 0.4, 0.5, 0.6)):
            q = replace(base, mode="fixed", fixed_rel_depth=r, fixed_reproj_px=px, fixed_min_views=1, fixed_prob=p)
            if tuple(label(q).items()) not in seen:
                out.append(q)
    return out


def label(p: FusionParams) -> dict:
    keys = {"nr2": ("tau0", "eps_per_mu", "eta_per_mu"), "d2hc": ("d2hc_prob",),
            "fixed": ("fixed_rel_depth", "fixed_reproj_px", "fixed_min_views", "fixed_prob")}[p.mode]
    d = asdict(p)
    return {"mode": p.mode, **{k: round(d[k], 6) for k in keys}}


def choose(rows: list[dict], min_precision: float) -> int:
    """Index of the row with the highest mean recall among those with mean precision >= ``min_precision``
    (the first such row on a tie); the highest F-score when none reaches it."""
    ok = [i for i, r in enumerate(rows) if r["precision"] >= min_precision]
    if ok:
        return max(ok, key=lambda i: rows[i]["recall"])
    return max(range(len(rows)), key=lambda i: rows[i]["fscore"])


def reconstruct(scene: Path, out: Path, num_depth: int, checkpoint: Path | None = None,
                smoothing: str | None = None) -> None:
    if (out / "depths").is_dir():
        return
    extra = ["--checkpoint", str(checkpoint)] if checkpoint else []
    extra += ["--smoothing", smoothing] if smoothing else []
    subprocess.run([NR2, "reconstruct", str(scene), "--out", str(out), "--num-depth", str(num_depth), *extra],
                   check=True, capture_output=True, text=True)


def score(scene, gt: np.ndarray, depth_dir: Path, params: FusionParams) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        report = fuse_depth_dir(scene, depth_dir, tmp, params)
        pts = read_ply(Path(tmp) / "points.ply").points if report.points else np.zeros((0, 3))
    e = point_errors(pts, gt)
    return {"points": int(report.points), "precision": e.precision, "recall": e.recall, "fscore": e.fscore}


def _loaded(scene_dir: Path, depth_dir: Path) -> tuple:
    """(scene, ground-truth points, depth folder): read once, scored with every setting."""
    scene = load_scene(scene_dir)
    return scene, read_ply(scene.gt_points_path).points, depth_dir


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calib", type=Path, required=True, help="folder for the calibration scenes and outputs")
    ap.add_argument("--seeds", type=int, nargs="+", required=True, help="nr2 synth seeds of the calibration scenes")
    ap.add_argument("--kind", default="object")
    ap.add_argument("--size", default="160x128")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--target", type=Path, required=True, help="the scene the chosen setting is applied to")
    ap.add_argument("--num-depth", type=int, default=64)
    ap.add_argument("--min-precision", type=float, default=0.90)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--smoothing", default=None,
                    help="smoothing of the depth maps (default: the service's); one --calib folder per value")
    ap.add_argument("--fine", action="store_true", help="add the finer one-view fixed grid (see grid())")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="weights to reconstruct with (default: the shipped ones); one --calib folder per checkpoint")
    args = ap.parse_args()
    pairs = []
    for seed in args.seeds:
        scene = args.calib / f"{args.kind}_{seed}"
        if not scene.is_dir():
            subprocess.run([NR2, "synth", str(scene), "--seed", str(seed), "--kind", args.kind, "--views",
                            str(args.views), "--size", args.size], check=True, capture_output=True, text=True)
        reconstruct(scene, args.calib / f"{args.kind}_{seed}_out", args.num_depth, args.checkpoint, args.smoothing)
        pairs.append(_loaded(scene, args.calib / f"{args.kind}_{seed}_out"))
    target_out = args.calib / "target_out"
    reconstruct(args.target, target_out, args.num_depth, args.checkpoint, args.smoothing)
    target = _loaded(args.target, target_out)
    settings = grid(args.fine)
    rows = []
    for p in settings:
        per = [score(*pair, p) for pair in pairs]
        rows.append({"setting": label(p), "precision": float(np.mean([r["precision"] for r in per])),
                     "recall": float(np.mean([r["recall"] for r in per])),
                     "fscore": float(np.mean([r["fscore"] for r in per]))})
    pick = choose(rows, args.min_precision)
    best, chosen = rows[pick], settings[pick]
    default = FusionParams(device="cpu")
    result = {"calibration": {"checkpoint": str(args.checkpoint or "shipped"),
                              "seeds": args.seeds, "kind": args.kind, "size": args.size, "views": args.views,
                              "num_depth": args.num_depth, "min_precision": args.min_precision,
                              "smoothing": args.smoothing or "default", "fine": args.fine},
              "grid": rows, "chosen": best,
              "target": {"scene": str(args.target), "chosen": score(*target, chosen),
                         "default": score(*target, default)}}
    for r in sorted(rows, key=lambda r: -r["recall"])[:12]:
        print(f"{r['setting']}: precision {r['precision']:.3f} recall {r['recall']:.3f} F {r['fscore']:.3f}")
    print("chosen on the calibration scenes:", best)
    print("target with the chosen setting:", result["target"]["chosen"])
    print("target with the default:", result["target"]["default"])
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
