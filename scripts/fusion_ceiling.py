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
  for a per-pixel filter built from these features), at several score thresholds;
- two more signals on top of a one-view rule: *free-space violations* (a source whose depth map sees a surface
  behind the pixel's point, with confidence > 0.5: the point floats in front of what that source sees, the
  classic visibility test of Merrell et al.'s fusion) and open3d's statistical outlier removal of the cloud;
  and the logistic regression again with the violation counts and 5x5 / 7x7 neighbourhood features
  (mean and minimum confidence, mean consistency, texture, largest depth jump) added.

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
        free_space = free_space_violations(uv, d, depths[srcs], torch.from_numpy(conf[srcs]), s_P_r)
        g = gt[r].reshape(-1)
        dn = d.numpy()
        log_d = np.log(np.maximum(depths[r].numpy(), 1e-9))
        pad = np.pad(log_d, 1, mode="edge")
        jump = np.max([np.abs(pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] - log_d)
                       for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0).reshape(-1)
        views.append({"d": dn, "conf": conf[r].reshape(-1), "psi": psi.numpy(), "phi": phi.numpy(),
                      "d_re": d_re.numpy(), "jump": jump, "has_gt": g > 0,
                      "free_space": free_space.numpy(), "texture": texture(scene.view(v).image_path, (H, W)),
                      "err": np.where(g > 0, np.abs(dn - g) / np.maximum(g, 1e-9), np.inf)})
    return views, cams, (H, W), read_ply(scene.gt_points_path).points


def free_space_violations(uv: torch.Tensor, depth: torch.Tensor, src_depths: torch.Tensor, src_conf: torch.Tensor,
                          s_P_r: torch.Tensor, margin: float = 0.01, min_conf: float = 0.5) -> torch.Tensor:
    """(N,) sources whose depth map, at the nearest pixel the point projects to, lies more than ``margin``
    (relative) behind the point with confidence > ``min_conf``: (N, 2) uv, (N,) depth, (S, H, W) source depths
    and confidences, (S, 4, 4) reference -> source pixel-depth transforms."""
    H, W = src_depths.shape[1:]
    uvd = torch.cat([uv * depth[:, None], depth[:, None]], 1).t()  # (3, N)
    xyz = s_P_r[:, :3, :3] @ uvd + s_P_r[:, :3, 3:4]  # (S, 3, N)
    z = xyz[:, 2]
    q = (xyz[:, :2] / torch.where(z > 0, z, torch.ones_like(z)).unsqueeze(1)).round()
    inside = (z > 0) & (q[:, 0] >= 0) & (q[:, 0] <= W - 1) & (q[:, 1] >= 0) & (q[:, 1] <= H - 1)
    qu, qv = q[:, 0].clamp(0, W - 1).long(), q[:, 1].clamp(0, H - 1).long()
    s_idx = torch.arange(len(src_depths)).unsqueeze(1)
    seen = src_depths[s_idx, qv, qu]
    sure = src_conf[s_idx, qv, qu] > min_conf
    return (inside & sure & (seen > z * (1 + margin))).sum(0)


def texture(image_path: Path, size: tuple[int, int]) -> np.ndarray:
    """(H * W,) mean absolute grey-level gradient of the image at the depth maps' size, 7x7 mean."""
    from PIL import Image

    grey = np.asarray(Image.open(image_path).convert("L").resize(size[::-1], Image.BILINEAR), np.float32) / 255
    grad = np.abs(np.diff(grey, axis=1, append=grey[:, -1:])) + np.abs(np.diff(grey, axis=0, append=grey[-1:]))
    return neighbourhood(grad.reshape(-1), size, 7, "mean")


def neighbourhood(values: np.ndarray, size: tuple[int, int], window: int, how: str) -> np.ndarray:
    """(H * W,) mean, min or max of (H * W,) values over a ``window`` square (edges replicated)."""
    t = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32)).view(1, 1, *size)
    t = torch.nn.functional.pad(t, (window // 2,) * 4, mode="replicate")
    if how == "mean":
        out = torch.nn.functional.avg_pool2d(t, window, 1)
    else:
        sign = 1 if how == "max" else -1
        out = sign * torch.nn.functional.max_pool2d(sign * t, window, 1)
    return out.reshape(-1).numpy()


def context_features(x: dict, size: tuple[int, int]) -> np.ndarray:
    """(N, F') the free-space violations and neighbourhood features, beside :func:`features`."""
    consistent = ((x["psi"] < 2) & (x["phi"] < 0.01)).sum(1).astype(np.float32)
    log_jump = np.log(x["jump"] + 1e-4)
    cols = [x["free_space"], neighbourhood(x["free_space"], size, 5, "mean"), neighbourhood(x["conf"], size, 5, "mean"),
            neighbourhood(x["conf"], size, 5, "min"), neighbourhood(consistent, size, 5, "mean"), x["texture"],
            neighbourhood(log_jump, size, 7, "max")]
    return np.c_[features(x), np.stack(cols, 1)]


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


def fixed(rel: float, px: float, views: int, prob: float, max_violations: int | None = None) -> Rule:
    def rule(x: dict) -> tuple[np.ndarray, np.ndarray]:
        used = (x["psi"] < px) & (x["phi"] < rel)
        keep = (used.sum(1) >= views) & (x["conf"] > prob)
        if max_violations is not None:
            keep &= x["free_space"] <= max_violations
        return keep, used & keep[:, None]
    return rule


def scored_above(threshold: float) -> Rule:
    """Keep the pixels whose learned score (``x["score"]``) is above ``threshold``; average as the fusion does."""
    def rule(x: dict) -> tuple[np.ndarray, np.ndarray]:
        keep = x["score"] > threshold
        return keep, (x["psi"] < 2) & (x["phi"] < 0.01) & keep[:, None]
    return rule


def remove_outliers(points: np.ndarray, neighbours: int = 16, std_ratio: float = 1.0) -> np.ndarray:
    """open3d's statistical outlier removal of (N, 3) points."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    return points[np.asarray(kept, dtype=np.int64)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene", type=Path, help="scene folder with gt_depths/ and gt_points.ply")
    ap.add_argument("depth_dir", type=Path, help="output of nr2 reconstruct (depths/, confidence/, cams/)")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    views, cams, size, gt_points = view_features(args.scene, args.depth_dir)
    lines = [f"# {args.scene} with the depth maps of {args.depth_dir}: what a fusion filter can reach",
             "# rule | pixels kept | share of them within 1 % | precision % | recall % | F"]

    def score(name: str, rule: Rule, post: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        pts, kept, good = [], 0, 0
        for r, x in enumerate(views):
            keep, used = rule(x)
            fused = (x["d"] + (x["d_re"] * used).sum(1)) / (1 + used.sum(1))
            pix = np.nonzero(keep)[0]
            kept += len(pix)
            good += int((x["err"][pix] < 0.01).sum())
            if len(pix):
                pts.append(world_points(cams[r], torch.from_numpy(pix), torch.from_numpy(fused[pix]).float(), size))
        cloud = np.concatenate(pts) if pts else np.zeros((0, 3))
        if post is not None and len(cloud):
            cloud = post(cloud)
        e = point_errors(cloud, gt_points)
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
        score(f"logistic filter fitted on this scene (in-sample), score > {t}", scored_above(t))
    score("fixed 1 %, 2 px, >= 1 view, conf > 0.5, no free-space violation", fixed(0.01, 2.0, 1, 0.5, 0))
    for k, ratio in ((16, 1.0), (16, 0.5)):
        score(f"fixed 1 %, 2 px, >= 1 view, conf > 0.5, then outlier removal ({k} neighbours, {ratio} std)",
              fixed(0.01, 2.0, 1, 0.5), lambda pts, k=k, ratio=ratio: remove_outliers(pts, k, ratio))
    X = np.concatenate([context_features(x, size) for x in views])
    model = fit_logistic(X, y)
    for x in views:
        x["score"] = model(context_features(x, size))
    for t in (0.5, 0.6, 0.7):
        score(f"logistic filter with free-space and neighbourhood features (in-sample), score > {t}", scored_above(t))
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
