"""``nr2 synth``: generate a synthetic scene with exact ground truth (MVSNet layout + gt_depths/, gt_points.ply)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import typer

from mvs.synth import DEFAULT_SIZE, KINDS, generate_scene
from nr2_cli.output import emit_json, result

_SIZE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_size(text: str) -> tuple[int, int]:
    """``"160x128"`` -> (160, 128).

    Raises:
        typer.BadParameter: anything that is not two positive integers joined by ``x``.
    """
    match = _SIZE.match(text)
    if match is None:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT such as 160x128, got {text!r}", param_hint="--size")
    return int(match.group(1)), int(match.group(2))


def _checked_size(text: str) -> str:
    """Option callback: refuse a malformed --size while the command line is parsed (usage error)."""
    parse_size(text)
    return text


def synth_cmd(
    out: Path = typer.Argument(..., help="Scene folder to create (must not exist or be empty)."),
    seed: int = typer.Option(..., "--seed", min=0, help="Random seed; the same seed gives byte-identical files."),
    kind: str = typer.Option("object", "--kind", help=f"Kind of world: {', '.join(KINDS)}."),
    views: int | None = typer.Option(None, "--views", help="Number of views (default depends on the kind)."),
    size: str = typer.Option(
        f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}", "--size", callback=_checked_size, help="Image size WIDTHxHEIGHT."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the scene files of an existing folder."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary."),
) -> None:
    """Generate a synthetic scene (object turntable, indoor room or outdoor street) with GT depth and points."""
    width, height = parse_size(size)
    start = time.perf_counter()
    path = generate_scene(out, seed, kind=kind, views=views, size=(width, height), overwrite=overwrite)
    seconds = time.perf_counter() - start
    count = len(list((path / "cams").glob("*_cam.txt")))
    if as_json:
        emit_json({"path": str(path), "kind": kind, "seed": seed, "views": count, "size": [width, height],
                   "seconds": round(seconds, 3)})
        return
    result(f"{kind} scene, seed {seed}, {count} views of {width}x{height} in {seconds:.2f} s: {path}")


def register(app: typer.Typer) -> None:
    app.command("synth")(synth_cmd)
