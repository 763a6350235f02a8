"""The ``sfm`` stage of a job submitted as photos without cameras (``images/`` only).

Structure from motion (:func:`mvs.importers.images.import_images`) turns the photos into an MVSNet
scene; its progress goes to the job as it runs (stage ``sfm``: the percent, ``Job.sfm`` with the
photos whose features are done, the verified pairs and the registered photos, and a log line per
step). The scene it writes (undistorted images, cams, pair.txt, the sparse model, ``sfm.json``) is
stored with the results under ``sfm/``, so the user gets the recovered cameras, and a resumed job
downloads it instead of running SfM again: views restored from an earlier attempt were computed with
exactly these cameras.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from api_schemas.jobs import JobParams, SfmStatus
from mvs.params import SFM_JOB_PARAMS
from mvs.scene import CAM_DIR, IMAGE_DIR, PAIR_FILE

if TYPE_CHECKING:
    from mvs.sfm.reconstruct import SfmProgress, SfmResult

log = logging.getLogger(__name__)

SFM_PREFIX = "sfm/"
"""Results folder of the SfM scene."""
SFM_DONE = SFM_PREFIX + "sfm.json"
"""Written last: its presence means the stored SfM scene is complete."""


def is_photo_scene(scene_dir: Path) -> bool:
    """True for an uploaded scene of photos only: an ``images/`` folder, no ``cams/`` and no ``pair.txt``."""
    return (
        (scene_dir / IMAGE_DIR).is_dir() and not (scene_dir / CAM_DIR).exists() and not (scene_dir / PAIR_FILE).exists()
    )


def sfm_options(params: JobParams, threads: int | None) -> Any:
    """The :class:`mvs.sfm.options.SfmOptions` of a job: its ``sfm_*`` parameters (see ``SFM_JOB_PARAMS``)."""
    from mvs.sfm.options import SfmOptions

    options = {field: getattr(params, name) for name, field in SFM_JOB_PARAMS.items()}
    return SfmOptions(**options, num_threads=threads or -1)


class SfmReporter:
    """Turns SfM progress into the job's ``sfm`` status, percent and log.

    Args:
        photos: photos uploaded.
        publish: stores ``(status dict, fraction of the stage, log message or None)``.
        should_cancel: polled between steps; a cancel raises ``mvs.pipeline.Canceled`` (never from
            inside COLMAP's mapper, whose callbacks must not raise).
    """

    def __init__(
        self,
        photos: int,
        publish: Callable[[dict[str, Any], float, str | None], None],
        should_cancel: Callable[[], bool],
    ) -> None:
        self.status = SfmStatus(step="features", photos=photos)
        self.publish = publish
        self.should_cancel = should_cancel
        self._last_step = ""

    def __call__(self, event: SfmProgress) -> None:
        from mvs.pipeline import Canceled

        update: dict[str, Any] = {"step": event.step}
        if event.step == "features":
            update["features_done"] = event.done
        elif event.step == "matching" and event.verified_pairs is not None:
            update["verified_pairs"] = event.verified_pairs
        elif event.step == "mapping":
            update["registered"] = event.done
        self.status = self.status.model_copy(update=update)
        # One log line per step change, per tenth of the photos' features, and per step's end.
        features_mark = event.step == "features" and (event.done == event.total or event.done % 10 == 0)
        loud = event.step != self._last_step or features_mark or event.done == event.total
        self._last_step = event.step
        self.publish(self.status.model_dump(mode="json"), event.fraction, event.message if loud else None)
        if not event.from_callback and self.should_cancel():
            raise Canceled()

    def finish(self, result: SfmResult) -> SfmStatus:
        """The final status: what registered, what was left out, and the warnings."""
        dropped = [name for part in result.parts[1:] for name in part]
        self.status = self.status.model_copy(
            update={
                "step": "done",
                "registered": len(result.registered),
                "points": result.points,
                "unregistered": result.unregistered,
                "dropped": dropped,
                "warnings": list(result.warnings),
            }
        )
        return self.status
