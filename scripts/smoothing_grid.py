"""The edge-aware smoothing's settings, measured: the figures of every setting from one network pass per view.

Reference view 0 of every scene with its best sources from ``pair.txt`` is swept once (the fast engine, the
service's; refinement radius and confidence radius the defaults); the refined plane index and the probability
mass are then smoothed with every combination of ``--lam``, ``--sigma`` and ``--min-confidence``
(:func:`mvs.smoothing.smooth_index`, the engine's code) and scored as ``nr2 evaluate`` scores (every pixel with
ground truth; abs rel capped at 100 % per pixel in the capped column). Figures per kind are means over scenes.

The choice rule: the setting with the lowest mean capped abs rel over all scenes among those
whose mean share within 1 % is at least that of no smoothing. Run it on a tuning set apart from the yardstick
(``bash scripts/make_eval_set_users.sh data_cache/tune_320x256 3 320x256 2300000``), then score the chosen
setting on the yardstick.

Usage:
    python scripts/smoothing_grid.py --scenes data_cache/tune_320x256 --num-depth 192 \\
        --lam 0.5 1 2 --sigma 24 32 --min-confidence 0.3 0.35 --keep-confidence 0.7 2 \\
        --cache data_cache/logits_tune_shipped_d192 --json docs/eval/smoothing_tune.json
The JSON is rewritten after every scene and scenes already in it are skipped, so a stopped run resumes.
With ``--cache DIR`` each scene's swept logits are kept there (float16; the figures of no smoothing equal
the live sweep's to within 0.01 points), so another grid on the same scenes needs no network pass; a cache
belongs to one checkpoint and one set of sweep settings (the folder name should say which).
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import torch

from mvs.evaluation import DECODING_COLUMNS, kind_table, resumable_scenes, sweep_reference
from mvs.inference import InferenceOptions, OnlineWTA, index_to_depth
from mvs.metrics.scores import depth_scores
from mvs.model.checkpoint import load_model
from mvs.smoothing import SmoothingOptions, smooth_index

NONE = "none"


def setting_key(lam: float, sigma: float, min_confidence: float, keep_confidence: float) -> str:
    return f"lam={lam:g} sigma={sigma:g} min_conf={min_confidence:g} keep={keep_confidence:g}"


class _Logits:
    """Collects the (1, H, W) logits of a sweep (for the cache)."""

    def __init__(self) -> None:
        self.planes: list[np.ndarray] = []

    def update(self, logit: torch.Tensor) -> None:
        self.planes.append(logit[0].float().cpu().numpy().astype(np.float16))


def swept_scene(model, folder: Path, options: InferenceOptions, max_dim: int, cache: Path | None) -> dict:
    """logits (D, H, W) float16, planes (D,), image (H, W, 3), gt (H, W) of reference view 0 of a scene: from
    ``cache/NAME.npz`` when it is there, else from one sweep (then written there)."""
    path = None if cache is None else cache / f"{folder.name}.npz"
    if path is not None and path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in ("logits", "planes", "image", "gt")}
    logits = _Logits()
    swept = sweep_reference(model, folder, options, max_dim, [logits])
    out = {"logits": np.stack(logits.planes), "planes": swept.planes[0].cpu().numpy(), "image": swept.image,
           "gt": swept.gt}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **out)
        tmp.replace(path)
    return out


def scene_figures(swept: dict, grid: list[tuple[float, float, float, float]], options: InferenceOptions) -> dict:
    """{setting: figures} of one swept reference view ("none": no smoothing)."""
    wta = OnlineWTA.over(torch.from_numpy(swept["logits"])[None], options.refine_radius, options.confidence_radius)
    planes = torch.from_numpy(swept["planes"])[None]
    index, mass = wta.refined_index(), wta.mass()
    image = torch.from_numpy(swept["image"])[None]

    def score(idx: torch.Tensor) -> dict:
        return depth_scores(index_to_depth(idx, planes)[0].cpu().numpy(), swept["gt"]).figures()

    out = {NONE: score(index)}
    for lam, sigma, min_conf, keep in grid:
        opts = SmoothingOptions(lam=lam, sigma=sigma, min_confidence=min_conf, keep_confidence=keep)
        out[setting_key(lam, sigma, min_conf, keep)] = score(smooth_index(index, mass, image, opts))
    return out


def means(results: dict[str, dict], setting: str, kind: str = "all") -> dict[str, float]:
    rows = [figs[setting] for name, figs in results.items() if kind == "all" or name.split("_")[0] == kind]
    return {c: float(np.mean([row[c] for row in rows])) for c, _ in DECODING_COLUMNS}


def choose(results: dict[str, dict]) -> str:
    """The lowest mean capped abs rel among the settings not worse than none within 1 %."""
    settings = next(iter(results.values())).keys()
    floor = means(results, NONE)["within_1"]
    admissible = [s for s in settings if means(results, s)["within_1"] >= floor]
    return min(admissible, key=lambda s: means(results, s)["abs_rel_capped"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, nargs="+", required=True, help="scene folders or folders of them")
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped weights")
    ap.add_argument("--num-depth", type=int, default=192)
    ap.add_argument("--num-src", type=int, default=4)
    ap.add_argument("--max-dim", type=int, default=640)
    ap.add_argument("--lam", type=float, nargs="+", default=[SmoothingOptions.lam])
    ap.add_argument("--sigma", type=float, nargs="+", default=[SmoothingOptions.sigma])
    ap.add_argument("--min-confidence", type=float, nargs="+", default=[SmoothingOptions.min_confidence])
    ap.add_argument("--keep-confidence", type=float, nargs="+", default=[SmoothingOptions.keep_confidence])
    ap.add_argument("--cache", type=Path, default=None,
                    help="folder of each scene's swept logits (float16): reused when there, written when not")
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--json", type=Path, default=None, help="per-scene figures (rewritten after every scene)")
    args = ap.parse_args()
    grid = list(itertools.product(args.lam, args.sigma, args.min_confidence, args.keep_confidence))
    for lam, sigma, min_conf, keep in grid:
        if lam < 0 or sigma <= 0 or not 0 <= min_conf <= 1 or keep < 0:
            ap.error(f"need lam >= 0, sigma > 0, 0 <= min-confidence <= 1, keep-confidence >= 0; "
                     f"got {lam}, {sigma}, {min_conf}, {keep}")
    model, _ = load_model(args.checkpoint)  # loaded even with a full cache: it names what was measured
    options = InferenceOptions(num_depth=args.num_depth, num_src=args.num_src, precision=args.precision,
                               smoothing="none")
    keys = [NONE] + [setting_key(*g) for g in grid]
    header = {"checkpoint": str(args.checkpoint or "shipped"), "num_depth": args.num_depth,
              "num_src": args.num_src, "precision": args.precision, "settings": keys}
    done = resumable_scenes(args.scenes, args.json, header, lambda folder: scene_figures(
        swept_scene(model, folder, options, args.max_dim, args.cache), grid, options))
    chosen = choose(done)
    print(f"chosen: {chosen}")
    shown = keys if len(keys) <= 5 else [NONE, chosen]  # a short grid: every setting
    print("\n".join(kind_table(done, shown, "smoothing")))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
