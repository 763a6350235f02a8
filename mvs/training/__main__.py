"""``python -m mvs.training``: ``nr2 train``'s training session with plain output and no CLI libraries.

For a machine whose Python has torch but maybe not the versions of typer/rich the ``nr2`` command needs (a lent
GPU machine, ``scripts/gpu_train.sh``). Options as ``nr2 train``'s of the same names.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mvs.errors import MVSError
from mvs.synth.photo_textures import PhotoBank
from mvs.training.config import TrainConfig
from mvs.training.session import train_session


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mvs.training", description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--config", type=Path, required=True, help="training config (.toml or .json)")
    ap.add_argument("--run-dir", type=Path, required=True, help="run folder (state, log, figures)")
    ap.add_argument("--cache-dir", type=Path, default=None, help="cache of generated scenes (default: RUN/cache)")
    ap.add_argument("--photo-bank", type=Path, default=None, help="photo crops saved by nr2 train --save-photo-bank")
    ap.add_argument("--prefill-workers", type=int, default=0, help="render the pool first with this many processes")
    ap.add_argument("--device", default=None, help="auto, cpu, cuda")
    ap.add_argument("--steps", type=int, default=None, help="override the total number of steps")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = ap.parse_args(argv)
    if args.prefill_workers < 0:
        ap.error(f"--prefill-workers must be >= 0, got {args.prefill_workers}")
    try:
        cfg = TrainConfig.from_file(args.config)
        overrides = {k: v for k, v in (("device", args.device), ("steps", args.steps), ("threads", args.threads))
                     if v is not None}
        cfg = cfg.with_overrides(**overrides)
        photos = PhotoBank.load(args.photo_bank) if args.photo_bank is not None else None
        train_session(cfg, args.run_dir, args.cache_dir, photos=photos, prefill_workers=args.prefill_workers,
                      log=lambda line: print(line, flush=True))
    except MVSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
