"""``nr2 train``: train NR2-Net on generated scenes (resumable)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from mvs.synth.photo_textures import PhotoBank
from mvs.training.config import TrainConfig
from mvs.training.trainer import Trainer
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
    trainer = Trainer(cfg, run_dir, cache_dir if cache_dir is not None else run_dir / "cache", log=info, photos=photos)
    if prefill_workers:
        start = time.perf_counter()
        made = trainer.prefill(prefill_workers)
        info(f"prefill: {made} scenes rendered with {prefill_workers} processes in {time.perf_counter() - start:.0f} s")

    def request_stop(signum: int, _frame: object) -> None:
        info(f"signal {signum}: saving the state after this step")
        trainer.stop_requested = True

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    if not fresh and trainer.resume():
        info(f"resumed {run_dir} at step {trainer.step}")
    elif cfg.init_from:
        parent = trainer.init_from(cfg.init_from)
        info(f"started {run_dir} from {cfg.init_from} (its step {parent})")
        trainer.log_validation()  # the parent's figures at this run's resolution: the mark to beat
    with Progress(
        TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[status]}"),
        TimeRemainingColumn(), console=stderr,
    ) as bar:
        task = bar.add_task("train", total=cfg.steps, completed=trainer.step, status="")

        def log(line: str) -> None:
            bar.console.print(line, highlight=False)
            bar.update(task, completed=trainer.step, status=line[:60])

        trainer.log = log
        trainer.run(on_step=lambda s: bar.update(task, completed=s.step,
                                                 status=f"loss {s.loss:.3f} acc {s.bin_accuracy:.2f}"))
    state = "stopped" if trainer.stop_requested else "done"
    info(f"{state}: {trainer.step} steps; checkpoint {run_dir / 'model.pt'}")


def register(app: typer.Typer) -> None:
    app.command("train")(train_cmd)
