"""What went wrong in a structure-from-motion run, in words that tell the user which photos to add or drop.

:func:`diagnose` fails the run (:class:`~mvs.errors.SfmError`) when fewer than ``min_registered``
photos registered in one model, and otherwise returns warnings: photos that registered nowhere,
and photos that formed models of their own, which are not used (the photos split into parts that
share no matches). Each unregistered photo is named with the reason read from COLMAP's database:
no features (blank, dark, blurred), no verified match with any other photo (another scene, too
little overlap), or matches that were not enough to place it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mvs.errors import SfmError
from mvs.sfm.options import SfmOptions

if TYPE_CHECKING:
    from mvs.sfm.reconstruct import PhotoStatus, SfmResult

MAX_LISTED = 20
"""Photos named in one message at most (the rest are counted)."""


def _names(names: list[str]) -> str:
    shown = ", ".join(names[:MAX_LISTED])
    return shown + (f" and {len(names) - MAX_LISTED} more" if len(names) > MAX_LISTED else "")


def why_unregistered(photo: PhotoStatus) -> str:
    """The likely reason a photo did not register, from its feature and match counts."""
    if photo.features == 0:
        return "no features found (blank, dark, blurred or featureless)"
    if photo.matched_photos == 0:
        return f"{photo.features} features but no verified match with any other photo"
    return f"matched {photo.matched_photos} other photo(s), too weakly to be placed"


def unregistered_lines(result: SfmResult) -> list[str]:
    """``name: reason`` for every photo in no model."""
    return [f"{p.name}: {why_unregistered(p)}" for p in result.photos if p.part is None]


def diagnose(result: SfmResult, options: SfmOptions) -> list[str]:
    """Warnings for a usable result; an error naming the photos for an unusable one.

    Raises:
        SfmError: fewer than ``options.min_registered`` photos registered in the largest model.
    """
    total = len(result.photos)
    unregistered = unregistered_lines(result)
    if len(result.registered) < options.min_registered:
        if not result.parts:
            what = "no pair of photos could start a model"
        else:
            what = f"the largest model holds only {len(result.registered)} ({_names(result.registered)})"
        verified_pairs = sum(p.matched_photos for p in result.photos) // 2
        detail = "; ".join(unregistered[:MAX_LISTED])
        raise SfmError(
            f"structure from motion registered fewer than {options.min_registered} of {total} photos: {what}; "
            f"{verified_pairs} photo pair(s) share verified matches. Unregistered: {detail}. The photos must "
            "show the same textured scene from viewpoints that overlap (each part seen by at least two "
            "others, with some sideways movement between them); add such photos or drop unrelated ones"
        )
    warnings = []
    if len(result.parts) > 1:
        dropped = [f"part {k + 1}: {_names(names)}" for k, names in enumerate(result.parts[1:], start=1)]
        warnings.append(
            f"the photos split into {len(result.parts)} separate models (the mapper could not connect them); "
            f"the largest ({len(result.registered)} photos) is used and the photos only in the others are "
            f"dropped ({'; '.join(dropped)}): add photos that bridge the parts, or drop the dropped ones"
        )
    if unregistered:
        warnings.append(
            f"{len(unregistered)} of {total} photos did not register and are left out: "
            f"{'; '.join(unregistered[:MAX_LISTED])}"
            f"{f' and {len(unregistered) - MAX_LISTED} more' if len(unregistered) > MAX_LISTED else ''}; "
            "drop them, or add photos between them and the others"
        )
    return warnings
