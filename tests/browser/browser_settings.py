"""Sizes of the browser tests' job, from the environment (small by default: the machine is shared)."""

from __future__ import annotations

import os

VIEWS = int(os.environ.get("NR2_BROWSER_VIEWS", "3"))
"""Views of the test scene (3: quick; the README's screenshots were taken with 5 views and 64 planes)."""
NUM_DEPTH = int(os.environ.get("NR2_BROWSER_NUM_DEPTH", "32"))
"""Depth planes of the test jobs."""
WAIT = float(os.environ.get("NR2_BROWSER_WAIT", "300"))
"""Longest wait, in seconds, for something a person would see (a job ending on a loaded CPU)."""
