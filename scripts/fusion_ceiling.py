"""How far any fusion filter can take a scene's depth maps: oracle filters and an in-sample learned filter.

For a reconstructed scene with ground truth (`nr2 reconstruct SCENE --out DIR`; the scene's gt_depths/ and
gt_points.ply), every pixel of every view gets the features a fusion filter can see (confidence, the
forward-backward consistency against its sources at several thresholds, the smallest relative depth
disagreements, the depth jump to its neighbours) and its true relative depth error. The cloud of the pixels
kept by a rule (their depths averaged with the consistent sources, as `mvs.fusion` does) is scored against
gt_points.ply at the default tau. Rules:

- all pixels, and oracles that keep the pixels whose true error is under a threshold (what a perfect filter
  could keep from these depth maps);
- the calibrated fixed fusion of docs/MODEL.md and its one-view variants;
- a logistic regression on the features above, fitted on this very scene (in-sample: an optimistic bound
  for a per-pixel filter built from these features), at several score thresholds.

Usage:
    python scripts/fusion_ceiling.py out/demo/scene out/demo_rec [--out docs/eval/demo_fusion_ceiling.txt]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from mvs.fusion.consistency import reprojection_errors, source_stack
from mvs.fusion.fuse import world_points
from mvs.geometry import relative_projection
from mvs.io.layout import depth_camera, view_files
from mvs.io.pfm import read_pfm
from mvs.io.ply import read_ply
from mvs.metrics.points import point_errors
from mvs.scene import load_scene

Rule = Callable[[dict], tuple[np.ndarray, np.ndarray]]


def view_features(scene_dir: Path, depth_dir: Path) -> tuple[list[dict], list, tuple[int, int], np.ndarray]:
    """Per view: depth, confidence, true error and the forward-backward checks against its sources."""
    scene = load_scene(scene_dir)
    ids = scene.view_ids
    depths = torch.from_numpy(np.stack([read_pfm(view_files(depth_dir, v)[0]) for v in ids])).float()
    conf = np.stack([read_pfm(view_files(depth_dir, v)[1]) for v in ids])
    gt = np.stack([read_pfm(scene_dir / "gt_depths" / f"{v:08d}.pfm") for v in ids])
    H, W = depths.shape[1:]
    cams = [depth_camera(scene, depth_dir, v, (H, W)) for v in ids]
    pos = {v: k for k, v in enumerate(ids)}
    idx = torch.arange(H * W)
    uv = torch.stack([idx % W, idx // W], 1).float()
    views = []
    for r, v in enumerate(ids):
        srcs = [pos[s] for s in scene.view(v).source_ids if s in pos]
        s_P_r = torch.from_numpy(np.stack([relative_projection(cams[s], cams[r]) for s in srcs])).float()
        r_P_s = torch.from_numpy(np.stack([relative_projection(cams[r], cams[s]) for s in srcs])).float()
        d = depths[r].reshape(-1)
        psi, phi, d_re = reprojection_errors(uv, d, source_stack(depths[srcs]), s_P_r, r_P_s)
        g = gt[r].reshape(-1)
        dn = d.numpy()
        log_d = np.log(np.maximum(depths[r].numpy(), 1e-9))
        pad = np.pad(log_d, 1, mode="edge")
        jump = np.max([np.abs(pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] - log_d)
                       for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0).reshape(-1)
        views.append({"d": dn, "conf": conf[r].reshape(-1), "psi": psi.numpy(), "phi": phi.numpy(),
                      "d_re": d_re.numpy(), "jump": jump, "has_gt": g > 0,
                      "err": np.where(g > 0, np.abs(dn - g) / np.maximum(g, 1e-9), np.inf)})
    return views, cams, (H, W), read_ply(scene.gt_points_path).points


def features(x: dict) -> np.ndarray:
    """(N, F) features of a view's pixels for the learned filter."""
    psi = np.where(np.isfinite(x["psi"]), x["psi"], 50.0)
    phi = np.where(np.isfinite(x["phi"]), x["phi"], 1.0)
    close = np.sort(np.where(psi < 2, phi, 1.0), 1)
    second = close[:, 1] if close.shape[1] > 1 else np.ones(len(close))
    cols = [x["conf"], np.log(x["jump"] + 1e-4), np.log(close[:, 0] + 1e-4), np.log(second + 1e-4),
            np.isfinite(x["psi"]).sum(1)]
    cols += [((phi < r) & (psi < 2)).sum(1) for r in (0.002, 0.005, 0.01, 0.02)]
    return np.stack(cols, 1).astype(np.float64)


def fit_logistic(X: np.ndarray, y: np.ndarray, iters: int = 30) -> Callable[[np.ndarray], np.ndarray]:
    """Newton's method on standardised features; returns the score function."""
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Z = np.c_[(X - mu) / sd, np.ones(len(X))]
    w = np.zeros(Z.shape[1])
    for _ in range(iters):
        p = 1 / (1 + np.exp(-Z @ w))
        hess = (Z * (p * (1 - p))[:, None]).T @ Z + 1e-3 * np.eye(len(w))
        w -= np.linalg.solve(hess, Z.T @ (p - y))
    return lambda F: 1 / (1 + np.exp(-np.c_[(F - mu) / sd, np.ones(len(F))] @ w))


def fixed(rel: float, px: float, views: int, prob: float) -> Rule:
    def rule(x: dict) -> tuple[np.ndarray, np.ndarray]:
        used = (x["psi"] < px) & (x["phi"] < rel)
        keep = (used.sum(1) >= views) & (x["conf"] > prob)
        return keep, used & keep[:, None]
    return rule


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene", type=Path, help="scene folder with gt_depths/ and gt_points.ply")
    ap.add_argument("depth_dir", type=Path, help="output of nr2 reconstruct (depths/, confidence/, cams/)")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    views, cams, size, gt_points = view_features(args.scene, args.depth_dir)
    lines = [f"# {args.scene} with the depth maps of {args.depth_dir}: what a fusion filter can reach",
             "# rule | pixels kept | share of them within 1 % | precision % | recall % | F"]

    def score(name: str, rule: Rule) -> None:
        pts, kept, good = [], 0, 0
        for r, x in enumerate(views):
            keep, used = rule(x)
            fused = (x["d"] + (x["d_re"] * used).sum(1)) / (1 + used.sum(1))
            pix = np.nonzero(keep)[0]
            kept += len(pix)
            good += int((x["err"][pix] < 0.01).sum())
            if len(pix):
                pts.append(world_points(cams[r], torch.from_numpy(pix), torch.from_numpy(fused[pix]).float(), size))
        e = point_errors(np.concatenate(pts) if pts else np.zeros((0, 3)), gt_points)
        lines.append(f"{name} | {kept} | {100 * good / max(kept, 1):.1f} | {100 * e.precision:.1f} | "
                     f"{100 * e.recall:.1f} | {e.fscore:.3f}")
        print(lines[-1], flush=True)

    score("all pixels", lambda x: (x["d"] > 0, np.zeros_like(x["psi"], dtype=bool)))
    for t in (0.002, 0.005, 0.01, 0.02):
        score(f"oracle: true error < {100 * t:g} %",
              lambda x, t=t: (x["err"] < t, np.zeros_like(x["psi"], dtype=bool)))
    score("fixed 1 %, 1 px, >= 2 views, no confidence threshold (calibrated, docs/MODEL.md)", fixed(0.01, 1.0, 2, 0.0))
    score("fixed 0.5 %, 2 px, >= 2 views, conf > 0.3 (the earlier calibration)", fixed(0.005, 2.0, 2, 0.3))
    score("fixed 0.5 %, 2 px, >= 1 view, conf > 0.3", fixed(0.005, 2.0, 1, 0.3))
    score("fixed 1 %, 2 px, >= 1 view, conf > 0.5", fixed(0.01, 2.0, 1, 0.5))
    X = np.concatenate([features(x) for x in views])
    y = np.concatenate([x["err"] < 0.01 for x in views]).astype(np.float64)
    model = fit_logistic(X, y)
    for x in views:
        x["score"] = model(features(x))
    for t in (0.5, 0.6, 0.7, 0.8):
        def learned(x: dict, t: float = t) -> tuple[np.ndarray, np.ndarray]:
            keep = x["score"] > t
            return keep, (x["psi"] < 2) & (x["phi"] < 0.01) & keep[:, None]
        score(f"logistic filter fitted on this scene (in-sample), score > {t}", learned)
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
