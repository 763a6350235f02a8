"""Rewrite tests/data/shipped_model_regression.npz from the shipped weights (mvs/weights/nr2net.pt).

Run this only when the shipped network is changed on purpose (new weights), and commit the new file with
the weights: tests/test_shipped_regression.py then pins the new output.

Usage: .venv/bin/python scripts/regenerate_model_regression.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from shipped_regression import EXPECTED, checkpoint_sha256, run_case  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    out = run_case()
    EXPECTED.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(EXPECTED, depth=out["depth"], confidence=out["confidence"],
                        checkpoint_sha256=np.array(checkpoint_sha256()))
    print(f"wrote {EXPECTED} ({EXPECTED.stat().st_size} bytes) for checkpoint {checkpoint_sha256()[:12]}")


if __name__ == "__main__":
    main()
