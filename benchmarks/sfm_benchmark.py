"""Structure-from-motion benchmark: accuracy against laser-registered cameras, time per image, growth with count.

Three parts, each on the data in ``../shared/data`` (skipped with a note when it is absent):

1. ``accuracy``: ``strecha_fountain-P11`` from its images alone (:func:`mvs.importers.images.import_images`,
   exhaustive matching) at 1600 px and 800 px; the recovered cameras are aligned to the data set's
   laser-registered cameras by a similarity (:mod:`mvs.sfm.alignment`) and every view's rotation error and
   centre error (relative to the scene extent, the largest distance between two true camera centres) are listed.
2. ``growth``: the first 3, 6 and 11 fountain photos at 800 px with exhaustive and with sequential matching
   (overlap 3): seconds per step and per image.
3. ``temple``: ``middlebury_templeSparseRing`` (16 views of a small object on black, 640x480): what registers
   and how well, against the data set's projection matrices.
4. ``depth``: NR2-Net depth maps of fountain views 0, 5 and 10 (192x128, 128 planes, shipped weights) from the
   SfM scene of part 1 (800 px) and from the scene of the true cameras (``nr2 import strecha``, depth range
   4-15 m); every pixel of the SfM map is carried into the true camera through the similarity and compared
   with the true-camera map there (relative depth difference).

Part 1 runs with ``refine_principal_point`` (the fountain's principal point is 15-17 px off the image centre,
which a centred principal point turns into a common tilt of about 0.5 degrees) and, for contrast, without it
at 800 px.

Run (the per-image times assume the machine to itself):

    .venv/bin/python benchmarks/sfm_benchmark.py --out docs/sfm_benchmark.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from mvs.errors import SfmError
from mvs.importers.images import import_images
from mvs.importers.projection_sets import read_projection_set
from mvs.importers.scene_writer import ImportOptions
from mvs.importers.strecha import import_strecha, read_strecha
from mvs.io.cams import read_cam
from mvs.io.pfm import read_pfm
from mvs.pipeline import ReconstructParams, reconstruct_depths
from mvs.sfm.alignment import pose_errors
from mvs.sfm.options import SfmOptions

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
if not DATA.is_dir():
    DATA = Path("/work/shared/data")
FOUNTAIN = DATA / "strecha_fountain-P11"
TEMPLE = DATA / "middlebury_templeSparseRing"


def run(photo_dir: Path, options: SfmOptions, work: Path, tag: str):
    """import_images into work/tag; returns (summary, sfm result, wall seconds)."""
    start = time.perf_counter()
    summary, result = import_images(photo_dir, work / tag, ImportOptions(), options)
    return summary, result, time.perf_counter() - start


def errors_against(summary, reference: dict[str, np.ndarray], scene: Path):
    """Pose errors of the imported views against reference world->camera transforms, by source name."""
    names = [v.name for v in summary.views]
    sfm = np.stack([read_cam(scene / "cams" / f"{v.id:08d}_cam.txt").cam_T_world for v in summary.views])
    ref = np.stack([reference[n] for n in names])
    return names, pose_errors(sfm, ref)


def subset(photos: Path, count: int, dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for path in sorted(photos.glob("*.jpg"))[:count]:
        os.link(path, dest / path.name) if not (dest / path.name).exists() else None
    return dest


def accuracy(work: Path, lines: list[str], record: dict) -> None:
    truth = {im.name: im.cam_T_world for im in read_strecha(FOUNTAIN)}
    lines += ["## 1. fountain-P11 from images alone vs its laser-registered cameras", ""]
    for max_dim, refine in ((1600, True), (800, True), (800, False)):
        tag = f"fountain{max_dim}" + ("" if refine else "_centred")
        options = SfmOptions(max_dim=max_dim, refine_principal_point=refine)
        summary, result, seconds = run(FOUNTAIN / "images", options, work, tag)
        names, err = errors_against(summary, truth, work / tag)
        record[tag] = {
            "registered": len(result.registered),
            "photos": len(result.photos),
            "seconds": seconds,
            "steps": result.seconds,
            "points": result.points,
            "reprojection_error_px": result.reprojection_error,
            "rotation_deg": err.rotation_deg.tolist(),
            "centre_relative": err.centre_relative.tolist(),
            "extent": err.extent,
            "names": names,
        }
        pp = "principal point refined" if refine else "principal point fixed at the image centre (the default)"
        lines += [
            f"### {max_dim} px, {pp}: {len(result.registered)} of {len(result.photos)} registered, "
            f"{result.points} points, "
            f"reprojection error {result.reprojection_error:.3f} px, {seconds:.1f} s in all "
            f"({seconds / len(result.photos):.2f} s per image: "
            + ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items())
            + ")",
            "",
            "| view | rotation error (deg) | centre error (% of extent) |",
            "|---|---:|---:|",
        ]
        for name, r, c in zip(names, err.rotation_deg, err.centre_relative, strict=True):
            lines.append(f"| {name} | {r:.3f} | {100 * c:.3f} |")
        lines += [
            f"| **median** | **{np.median(err.rotation_deg):.3f}** | **{100 * np.median(err.centre_relative):.3f}** |",
            f"| max | {err.rotation_deg.max():.3f} | {100 * err.centre_relative.max():.3f} |",
            "",
            f"Scene extent (largest distance between two true camera centres): {err.extent:.3f} m; "
            f"similarity scale {err.similarity.scale:.4f}.",
            "",
        ]


def growth(work: Path, lines: list[str], record: dict) -> None:
    lines += [
        "## 2. Time per image and growth with the image count (fountain photos, 800 px)",
        "",
        "| photos | matcher | features (s) | matching (s) | mapping (s) | undistortion (s) | total (s) "
        "| s / image | registered |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for count in (3, 6, 11):
        photos = subset(FOUNTAIN / "images", count, work / f"photos{count}")
        for matcher in ("exhaustive", "sequential"):
            options = SfmOptions(max_dim=800, matcher=matcher, overlap=3)
            _, result, seconds = run(photos, options, work, f"grow{count}{matcher}")
            s = result.seconds
            record[f"growth_{count}_{matcher}"] = {"seconds": seconds, "steps": s, "registered": len(result.registered)}
            lines.append(
                f"| {count} | {matcher} | {s['features']:.2f} | {s['matching']:.2f} | {s['mapping']:.2f} | "
                f"{s['undistortion']:.2f} | {seconds:.2f} | {seconds / count:.2f} | {len(result.registered)} |"
            )
    lines.append("")


def temple(work: Path, lines: list[str], record: dict) -> None:
    truth = {im.name: im.cam_T_world for im in read_projection_set(TEMPLE / "templeSR_par.txt")}
    lines += ["## 3. Middlebury templeSparseRing (16 views, 640x480)", ""]
    for matcher in ("exhaustive",):
        try:
            summary, result, seconds = run(TEMPLE, SfmOptions(max_dim=None, matcher=matcher), work, "temple")
        except SfmError as exc:
            record["temple"] = {"error": str(exc)}
            lines += [f"SfM failed: {exc}", ""]
            return
        names, err = errors_against(summary, truth, work / "temple")
        record["temple"] = {
            "registered": result.registered,
            "unregistered": result.unregistered,
            "parts": result.parts,
            "per_photo": result.to_dict()["per_photo"],
            "rotation_deg": err.rotation_deg.tolist(),
            "centre_relative": err.centre_relative.tolist(),
            "names": names,
            "warnings": result.warnings,
            "seconds": seconds,
            "points": result.points,
        }
        lines += [
            f"{len(result.registered)} of {len(result.photos)} registered ({seconds:.1f} s, {result.points} points); "
            f"models: {[len(p) for p in result.parts]}; unregistered: {result.unregistered or 'none'}",
            "",
            "| photo | features | matched photos | registered | rotation error (deg) | centre error (% of extent) |",
            "|---|---:|---:|---|---:|---:|",
        ]
        by_name = dict(zip(names, zip(err.rotation_deg, err.centre_relative, strict=True), strict=True))
        for p in result.photos:
            r, c = by_name.get(p.name, (None, None))
            lines.append(
                f"| {p.name} | {p.features} | {p.matched_photos} | {'yes' if p.part == 0 else 'no'} | "
                + (f"{r:.3f} | {100 * c:.3f} |" if r is not None else "- | - |")
            )
        lines += ["", *[f"warning: {w}" for w in result.warnings], ""]


def depth_agreement(sfm_dir: Path, true_dir: Path, view: int, sim) -> dict:
    """Carry every pixel of the SfM depth map into the true camera and compare depths there."""
    d_sfm = read_pfm(sfm_dir / "depths" / f"{view:08d}.pfm").astype(np.float64)
    d_true = read_pfm(true_dir / "depths" / f"{view:08d}.pfm").astype(np.float64)
    confidence = read_pfm(sfm_dir / "confidence" / f"{view:08d}.pfm")
    cam_sfm = read_cam(sfm_dir / "cams" / f"{view:08d}_cam.txt")
    cam_true = read_cam(true_dir / "cams" / f"{view:08d}_cam.txt")
    rows, cols = np.nonzero(d_sfm > 0)
    z = d_sfm[rows, cols]
    rays = np.linalg.inv(cam_sfm.K) @ np.stack([cols, rows, np.ones_like(z)])  # engine: pixel centres at integers
    world_sfm = (np.linalg.inv(cam_sfm.cam_T_world) @ np.vstack([rays * z, np.ones_like(z)]))[:3].T
    world = sim.apply(world_sfm)
    cam = cam_true.cam_T_world[:3, :3] @ world.T + cam_true.cam_T_world[:3, 3:4]
    pix = cam_true.K @ cam
    u, v = np.rint(pix[0] / pix[2]).astype(int), np.rint(pix[1] / pix[2]).astype(int)
    height, width = d_true.shape
    inside = (cam[2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    ref = d_true[v[inside], u[inside]]
    ok = ref > 0
    rel = np.abs(cam[2][inside][ok] - ref[ok]) / ref[ok]
    confident = confidence[rows, cols][inside][ok] > 0.5
    return {
        "view": view,
        "pixels": int(len(rel)),
        "median_rel": float(np.median(rel)),
        "within_1pct": float(np.mean(rel < 0.01)),
        "within_5pct": float(np.mean(rel < 0.05)),
        "confident_share": float(np.mean(confident)),
        "confident_median_rel": float(np.median(rel[confident])) if confident.any() else None,
        "confident_within_5pct": float(np.mean(rel[confident] < 0.05)) if confident.any() else None,
    }


def depth(work: Path, lines: list[str], record: dict) -> None:
    sfm_scene = work / "fountain800"
    truth = {im.name: im.cam_T_world for im in read_strecha(FOUNTAIN)}
    summary = json.loads((sfm_scene / "import.json").read_text())
    names = [v["name"] for v in summary["views"]]
    sfm = np.stack([read_cam(sfm_scene / "cams" / f"{k:08d}_cam.txt").cam_T_world for k in range(len(names))])
    sim = pose_errors(sfm, np.stack([truth[n] for n in names])).similarity
    true_scene = work / "fountain_true"
    import_strecha(FOUNTAIN, true_scene, ImportOptions(max_dim=800), depth_range=(4.0, 15.0))
    views = (0, 5, 10)
    params = ReconstructParams(num_depth=128, max_dim=192, views=views, num_src=4, device="cpu")
    timings = {}
    for tag, scene in (("sfm", sfm_scene), ("true", true_scene)):
        start = time.perf_counter()
        reconstruct_depths(scene, work / f"depth_{tag}", params)
        timings[tag] = time.perf_counter() - start
    rows = [depth_agreement(work / "depth_sfm", work / "depth_true", v, sim) for v in views]
    record["depth"] = {"views": rows, "seconds": timings}
    lines += [
        "## 4. NR2-Net depth maps from SfM cameras vs from the true cameras (fountain, 192x128, 128 planes)",
        "",
        "Each pixel of the SfM-camera depth map is carried into the true camera by the similarity of part 1 "
        "(800 px, principal point refined) and compared with the true-camera depth map there.",
        "",
        "| view | pixels compared | median relative difference | within 1 % | within 5 % "
        "| confidence > 0.5: share, median difference, within 5 % |",
        "|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        confident = (
            f"{100 * r['confident_share']:.1f} %, {100 * r['confident_median_rel']:.2f} %, "
            f"{100 * r['confident_within_5pct']:.1f} %"
            if r["confident_median_rel"] is not None
            else "none"
        )
        lines.append(
            f"| {r['view']} | {r['pixels']} | {100 * r['median_rel']:.2f} % | {100 * r['within_1pct']:.1f} % | "
            f"{100 * r['within_5pct']:.1f} % | {confident} |"
        )
    lines += [
        "",
        f"Depth stage: {timings['sfm']:.0f} s (SfM scene) and {timings['true']:.0f} s (true scene) "
        "for 3 views on the CPU.",
        "",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "sfm_benchmark.md")
    parser.add_argument("--parts", default="accuracy,depth,growth,temple")
    parser.add_argument("--note", default="", help="A line about the conditions (e.g. other load on the machine).")
    args = parser.parse_args()
    import pycolmap

    lines = [
        "# Structure from motion (pycolmap) on the 2-core machine",
        "",
        f"Generated by `benchmarks/sfm_benchmark.py` on {platform.node() or 'this machine'}: "
        f"{os.cpu_count()} CPU cores, pycolmap {pycolmap.__version__}, CPU SIFT, Python {platform.python_version()}.",
        "",
    ]
    if args.note:
        lines += [args.note, ""]
    record: dict = {"cpu_count": os.cpu_count(), "pycolmap": pycolmap.__version__, "note": args.note}

    def save() -> None:  # after every part, so a run cut short keeps what it measured
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(lines) + "\n")
        args.out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")

    work = Path(tempfile.mkdtemp(prefix="nr2-sfm-bench-"))
    try:
        if not FOUNTAIN.is_dir():
            lines.append(f"{FOUNTAIN} is absent: nothing measured.")
        parts = args.parts.split(",") if FOUNTAIN.is_dir() else []
        steps = [
            ("accuracy", accuracy),
            ("depth", depth if "accuracy" in parts else None),
            ("growth", growth),
            ("temple", temple if TEMPLE.is_dir() else None),
        ]
        for name, part in steps:
            if name in parts and part is not None:
                part(work, lines, record)
                save()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    save()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
