"""``nr2 evaluate``: depth accuracy of NR2-Net checkpoints and the plane-sweep NCC baseline on scenes with GT."""

from __future__ import annotations

import math
from pathlib import Path

import typer
from rich.table import Table

from mvs.device import resolve_device
from mvs.errors import ConfigError
from mvs.evaluation import NCC_LABEL, EvaluationTable, Method, NCCMethod, NetworkMethod, evaluate, find_scenes
from mvs.params import MAX_DIM, NUM_DEPTH, NUM_SRC, SMOOTHING
from nr2_cli import output

# Figure -> column header; every figure is shown in percent.
_COLUMNS = (
    ("abs_rel", "abs rel"),
    ("within_1", "<1%"),
    ("within_2", "<2%"),
    ("within_5", "<5%"),
    ("within_10", "<10%"),
    ("abs_rel_capped", "rel cap"),
    ("coverage", "cover"),
)


def _percent(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{100.0 * value:.2f}"


def _seconds(value: float | None) -> str:
    return "-" if value is None or math.isnan(value) else f"{value:.2f}"


def _labels(checkpoints: list[Path], labels: list[str], with_ncc: bool) -> list[str]:
    """One label per checkpoint: the given ones, else the file stems (made unique)."""
    if labels and len(labels) != len(checkpoints):
        raise ConfigError(f"--label given {len(labels)} time(s) for {len(checkpoints)} --checkpoint(s); give one each")
    chosen = list(labels) if labels else [p.stem for p in checkpoints]
    if not labels:
        for i, name in enumerate(chosen):
            if chosen.count(name) > 1 or (with_ncc and name == NCC_LABEL):
                chosen[i] = f"{name}#{i + 1}"
    taken = [NCC_LABEL] if with_ncc else []
    for name in chosen:
        if name in taken:
            raise ConfigError(f"--label {name!r} is used twice (labels must be unique; {NCC_LABEL!r} is the baseline)")
        taken.append(name)
    return chosen


def _scene_table(table: EvaluationTable, data: dict) -> Table:
    view = Table(title=f"scene {data['name']} (figures in %)", title_justify="left")
    view.add_column("method")
    view.add_column("views", justify="right")
    for _, header in _COLUMNS:
        view.add_column(header, justify="right")
    view.add_column("s/view", justify="right")
    for method in table.methods:
        row = data["methods"][method]
        view.add_row(
            method, str(row["views"]), *(_percent(row[key]) for key, _ in _COLUMNS), _seconds(row["seconds_per_view"])
        )
    return view


def _overall_table(table: EvaluationTable, data: dict) -> Table:
    view = Table(title=f"overall: mean over {len(table.scenes)} scene(s) (figures in %)", title_justify="left")
    view.add_column("method")
    view.add_column("scenes", justify="right")
    view.add_column("views", justify="right")
    for _, header in _COLUMNS:
        view.add_column(header, justify="right")
    view.add_column("s/view", justify="right")
    for method in table.methods:
        row = data["overall"][method]
        view.add_row(
            method,
            str(row["scenes"]),
            str(row["views"]),
            *(_percent(row[key]) for key, _ in _COLUMNS),
            _seconds(row["seconds_per_view"]),
        )
    return view


def evaluate_cmd(
    scene_dirs: list[Path] = typer.Argument(
        None, help="More scene folders (so that --scenes A B C works).", metavar="DIR"
    ),
    scenes: list[Path] = typer.Option(
        [], "--scenes", "-s", help="A scene, or a folder of scenes, each with gt_depths/."
    ),
    checkpoint: list[Path] = typer.Option([], "--checkpoint", "-c", help="An NR2-Net checkpoint to evaluate (repeat)."),
    label: list[str] = typer.Option([], "--label", help="Name of each --checkpoint in the tables, in order."),
    num_depth: int = typer.Option(NUM_DEPTH.default, help="Depth planes D (every method)."),
    max_dim: int = typer.Option(MAX_DIM.default, help="Longest image side after downscaling (every method)."),
    num_src: int = typer.Option(NUM_SRC.default, help="Source views per reference (every method)."),
    ncc_window: int = typer.Option(7, help="NCC window side (odd)."),
    ncc_best_k: int = typer.Option(2, help="NCC: mean of the best k source scores per pixel."),
    device: str = typer.Option("auto", help="auto, cpu, cuda, cuda:N."),
    precision: str = typer.Option("auto", help="Network precision: auto, fp32, bf16 or fp16 (CUDA)."),
    json_out: str | None = typer.Option(None, "--json", help="Write the figures as JSON to this file ('-': stdout)."),
    no_ncc: bool = typer.Option(False, "--no-ncc", help="Leave out the plane-sweep NCC baseline."),
    max_refs: int | None = typer.Option(None, "--max-refs", help="Reference views evaluated per scene (default: all)."),
    smoothing: str = typer.Option(SMOOTHING.default, help=f"{SMOOTHING.doc} Every checkpoint. One of: "
                                  f"{', '.join(SMOOTHING.choices or ())}."),
) -> None:
    """Relative depth error and shares within 1/2/5/10 % per scene and overall, for each method."""
    folders = find_scenes([*scenes, *(scene_dirs or [])]) if (scenes or scene_dirs) else []
    if not folders:
        raise ConfigError("no scene given: pass --scenes DIR (a scene or a folder of scenes)")
    names = _labels(list(checkpoint), list(label), with_ncc=not no_ncc)
    resolve_device(device)  # an unusable device fails now, not after the first scene
    methods: dict[str, Method] = {}
    if not no_ncc:
        methods[NCC_LABEL] = NCCMethod(
            num_depth=num_depth, max_dim=max_dim, num_src=num_src, window=ncc_window, best_k=ncc_best_k, device=device
        )
    for name, path in zip(names, checkpoint, strict=True):
        methods[name] = NetworkMethod(
            path, num_depth=num_depth, max_dim=max_dim, num_src=num_src, device=device, precision=precision,
            smoothing=smoothing,
        )
    if not methods:
        raise ConfigError("nothing to evaluate: --no-ncc and no --checkpoint")
    settings = {
        "num_depth": num_depth,
        "max_dim": max_dim,
        "num_src": num_src,
        "ncc_window": ncc_window,
        "ncc_best_k": ncc_best_k,
        "max_refs": max_refs,
        "smoothing": smoothing,
        "checkpoints": {name: str(path) for name, path in zip(names, checkpoint, strict=True)},
    }
    table = evaluate(folders, methods, progress=output.info, settings=settings, max_refs=max_refs)
    data = table.to_dict()
    if json_out == "-":
        output.emit_json(data)
        return
    for scene in data["scenes"]:
        output.stdout.print(_scene_table(table, scene))
    output.stdout.print(_overall_table(table, data))
    if json_out is not None:
        table.write_json(json_out)
        output.info(f"figures written to {json_out}")


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate_cmd)
