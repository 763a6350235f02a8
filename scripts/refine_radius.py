"""The sub-plane refinement's radius, measured: the figures of several radii from one network pass per view.

The refined depth is the probability-weighted mean plane index over the winning plane and its r neighbours
on each side (:class:`mvs.inference.OnlineWTA`; r = 0 is the plain argmax). One sweep per reference view (the
fast engine, the service's) feeds one winner-take-all that keeps the widest window; every radius up to it is
read from that window and scored against the ground truth as ``nr2 evaluate`` scores (every pixel with ground
truth; a hole is an error of 100 %). Reference view 0 of every scene with its best sources from ``pair.txt``;
figures per kind are means over scenes, as in ``scripts/eval_by_kind.py``.

Usage:
    python scripts/refine_radius.py --scenes data_cache/eval_320x256 --num-depth 192 \
        --radii 0 1 2 3 4 6 8 --json docs/eval/refine_radius_320x256.json
The JSON is rewritten after every scene and scenes already in it are skipped, so a stopped run resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mvs.evaluation import kind_table, resumable_scenes, sweep_reference
from mvs.inference import InferenceOptions, OnlineWTA, index_to_depth
from mvs.metrics.scores import depth_scores
from mvs.model.checkpoint import load_model


def scene_figures(model, folder: Path, radii: list[int], options: InferenceOptions, max_dim: int) -> dict:
    """{radius: figures} of reference view 0 of one scene, from one sweep."""
    wta = OnlineWTA(max(radii))
    swept = sweep_reference(model, folder, options, max_dim, [wta])
    return {str(r): depth_scores(index_to_depth(wta.refined_index(r), swept.planes)[0].cpu().numpy(),
                                 swept.gt).figures() for r in radii}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, nargs="+", required=True, help="scene folders or folders of them")
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped weights")
    ap.add_argument("--num-depth", type=int, default=192)
    ap.add_argument("--num-src", type=int, default=4)
    ap.add_argument("--max-dim", type=int, default=640)
    ap.add_argument("--radii", type=int, nargs="+", default=[0, 1, 2, 3, 4, 6, 8])
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--json", type=Path, default=None, help="per-scene figures (rewritten after every scene)")
    args = ap.parse_args()
    radii = sorted(set(args.radii))
    if radii[0] < 0:
        ap.error(f"--radii must be >= 0, got {radii[0]}")
    model, _ = load_model(args.checkpoint)
    options = InferenceOptions(num_depth=args.num_depth, num_src=args.num_src, precision=args.precision)
    header = {"checkpoint": str(args.checkpoint or "shipped"), "num_depth": args.num_depth,
              "num_src": args.num_src, "precision": args.precision, "radii": radii}
    done = resumable_scenes(args.scenes, args.json, header,
                            lambda folder: scene_figures(model, folder, radii, options, args.max_dim))
    print("\n".join(kind_table(done, [str(r) for r in radii], "radius")))

if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
