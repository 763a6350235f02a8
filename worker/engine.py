"""The depth engine as the worker uses it: the network loaded once per process, then
``mvs.pipeline.reconstruct`` per job."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from api_schemas.jobs import JobParams
from mvs.params import ReconstructParams

if TYPE_CHECKING:
    from mvs.pipeline import ProgressEvent, ReconstructResult

Reconstruct = Callable[..., "ReconstructResult"]
"""``mvs.pipeline.reconstruct`` or a function with its signature."""


def to_reconstruct_params(params: JobParams, device: str) -> ReconstructParams:
    """The engine's parameters for a job's frozen API parameters on this worker's device.

    Raises:
        mvs.errors.ConfigError: a combination the engine refuses.
    """
    return ReconstructParams.from_job(params, device)


def threads_per_job(configured: int | None, jobs_at_once: int) -> int:
    """CPU threads for each job: the configured number, else the cores shared out among parallel jobs.

    More OpenMP threads than free cores is far worse than too few: a thread that loses its core makes
    every parallel region of the others wait (measured on a 2-core machine: a view 30 times slower).
    """
    if configured is not None:
        return configured
    return max(1, (os.cpu_count() or 1) // max(1, jobs_at_once))


class Engine:
    """Loads the checkpoint on first use (in the worker process, after any fork) and keeps it."""

    def __init__(
        self, checkpoint: Path | None, device: str, reconstruct: Reconstruct | None = None, threads: int | None = None
    ) -> None:
        self.checkpoint = checkpoint
        self.device = device
        self.threads = threads
        self._reconstruct = reconstruct
        self._model: Any = None
        self._lock = threading.Lock()

    @property
    def loaded(self) -> bool:
        return self._model is not None

    def model(self) -> Any:
        """The network (loaded once per process).

        Raises:
            mvs.errors.CheckpointError: the checkpoint cannot be loaded.
        """
        with self._lock:
            if self._model is None:
                from mvs.pipeline import load_engine_model

                if self.threads is not None:
                    import torch

                    torch.set_num_threads(self.threads)
                self._model = load_engine_model(self.checkpoint)
            return self._model

    def reconstruct(
        self,
        scene_dir: Path,
        out_dir: Path,
        params: JobParams,
        *,
        progress: Callable[[ProgressEvent], None],
        should_cancel: Callable[[], bool],
    ) -> ReconstructResult:
        """Run the whole engine on a scene folder, skipping views already in ``out_dir``."""
        if self._reconstruct is None:
            from mvs.pipeline import reconstruct

            self._reconstruct = reconstruct
        return self._reconstruct(
            scene_dir,
            out_dir,
            to_reconstruct_params(params, self.device),
            checkpoint=self.checkpoint,
            model=self.model(),
            progress=progress,
            should_cancel=should_cancel,
            skip_existing=True,
        )
