"""``nr2 train``: train NR2-Net on generated scenes (resumable)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from mvs.synth.photo_textures import PhotoBank
from mvs.training.config import TrainConfig
from mvs.training.session import train_session
from mvs.training.trainer import StepStats, Trainer
from nr2_cli.output import info, stderr


def train_cmd(
    config: Path | None = typer.Option(None, "--config", "-c", help="Training config (.toml or .json)."),
    run_dir: Path = typer.Option(Path("runs/nr2"), "--run-dir", help="Run folder (state, log, figures)."),
    cache_dir: Path | None = typer.Option(None, "--cache-dir", help="Cache of generated scenes (default: RUN/cache)."),
    steps: int | None = typer.Option(None, help="Override the total number of steps."),
    non_local: bool | None = typer.Option(None, "--non-local/--baseline", help="Full NR2-Net or the Baseline."),
    threads: int | None = typer.Option(None, help="Torch CPU threads."),
    device: str | None = typer.Option(None, help="auto, cpu, cuda."),
    fresh: bool = typer.Option(False, "--fresh", help="Ignore an existing state in the run folder."),
    init_from: Path | None = typer.Option(None, "--init-from",
                                          help="Start a new run from another run's state.pt (weights, Adam moments)."),
    photo_dir: list[Path] | None = typer.Option(None, "--photo-dir",
                                                help="Directory of real photographs for photo textures "
                                                     "(replaces the config's photo_dirs; repeatable)."),
    photo_bank: Path | None = typer.Option(None, "--photo-bank",
                                           help="Photo crops saved by --save-photo-bank (for a machine that cannot "
                                                "see the photographs), instead of reading photo_dirs."),
    save_photo_bank: Path | None = typer.Option(None, "--save-photo-bank",
                                                help="Write the config's photo crops to this .npz file and exit."),
    prefill_workers: int = typer.Option(0, "--prefill-workers", min=0,
                                        help="Before training, render every scene of the pool and the validation "
                                             "set not cached yet with this many processes (0: render on demand)."),
) -> None:
    """Train (or resume training) NR2-Net with cross-entropy over inverse-depth bins."""
    cfg = TrainConfig.from_file(config) if config is not None else TrainConfig()
    overrides: dict = {}
    if steps is not None:
        overrides["steps"] = steps
    if threads is not None:
        overrides["threads"] = threads
    if device is not None:
        overrides["device"] = device
    if non_local is not None:
        overrides["model_non_local"] = non_local
    if init_from is not None:
        overrides["init_from"] = str(init_from)
    if photo_dir:
        overrides["photo_dirs"] = tuple(str(p) for p in photo_dir)
    cfg = cfg.with_overrides(**overrides)
    if save_photo_bank is not None:
        bank = Trainer.photo_bank(cfg)
        bank.save(save_photo_bank)
        info(f"{len(bank)} photo crops from {list(cfg.photo_dirs)} written to {save_photo_bank}")
        return
    photos = PhotoBank.load(photo_bank) if photo_bank is not None else None
    with Progress(
        TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[status]}"),
        TimeRemainingColumn(), console=stderr,
    ) as bar:
        task = bar.add_task("train", total=cfg.steps, completed=0, status="")

        def start(trainer: Trainer) -> None:
            bar.update(task, completed=trainer.step)

            def log(line: str) -> None:
                bar.console.print(line, highlight=False)
                bar.update(task, completed=trainer.step, status=line[:60])

            trainer.log = log

        def step(s: StepStats) -> None:
            bar.update(task, completed=s.step, status=f"loss {s.loss:.3f} acc {s.bin_accuracy:.2f}")

        train_session(cfg, run_dir, cache_dir, photos=photos, prefill_workers=prefill_workers, fresh=fresh, log=info,
                      on_start=start, on_step=step)


def register(app: typer.Typer) -> None:
    app.command("train")(train_cmd)
