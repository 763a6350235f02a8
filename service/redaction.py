"""Absolute server paths never leave the server: job log lines and job errors (which clients read)
name files relative to the scene (``images/00000003.png``) or the results (``results/depths/...``),
and any other absolute path by its last component.

>>> public_text("/var/lib/nr2/work/jobs/0123456789abcdef0123456789abcdef/scene/cams/00000001_cam.txt: bad")
'cams/00000001_cam.txt: bad'
>>> public_text("wrote /var/lib/nr2/work/jobs/0123456789abcdef0123456789abcdef/out/points.ply")
'wrote results/points.ply'
>>> public_text("loading /var/lib/nr2/work/jobs/0123456789abcdef0123456789abcdef/scene")
'loading the scene'
>>> public_text("cannot open /opt/nr2/weights/nr2.pt (see http://x.org/a/b)")
'cannot open …/nr2.pt (see http://x.org/a/b)'
>>> public_text("upload it first (PUT /jobs/{id}/files/{path})")
'upload it first (PUT /jobs/{id}/files/{path})'
"""

from __future__ import annotations

import re

_JOB_FOLDER = re.compile(r"(?<![\w/.:~-])/(?:[^\s'\"/]+/)*jobs/[0-9a-f]{32}/(scene|out)(?:/|(?=[\s'\":,;)]|$))")
_ROOTS = "home|root|tmp|var|opt|srv|mnt|media|data|work|usr|etc|run|private|Users|nix|scratch"
_ABSOLUTE = re.compile(rf"(?<![\w/.:~-])/(?:{_ROOTS})/(?:[^\s'\"/:,;()]+/)*(?=[^\s'\"/:,;()]+)")
"""A file-system path (by its first folder, so API paths such as ``/jobs/{id}/files/...`` stay)."""


def _relative(match: re.Match[str]) -> str:
    """A job folder's prefix made relative; the folder named alone becomes "the scene" / "results"."""
    scene = match.group(1) == "scene"
    if match.group(0).endswith("/"):
        return "" if scene else "results/"
    return "the scene" if scene else "results"


def public_text(text: str) -> str:
    """``text`` with the job folders made relative and other absolute paths cut to their last part."""
    text = _JOB_FOLDER.sub(_relative, text)
    return _ABSOLUTE.sub("…/", text)
