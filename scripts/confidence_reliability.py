"""Reliability of the confidence rules: share of pixels within 1 % (and 2 %, 5 %) per confidence bin.

One network pass per reference view gives the paper's max probability and the probability mass of the
winner and its r = 1, 2, 3 neighbours; the tables go to stdout as Markdown and to --json.

Usage:
    python scripts/confidence_reliability.py --scenes data_cache/eval --per-kind 3 --num-depth 64 \
        [--checkpoint mvs/weights/nr2net.pt] [--json docs/eval/confidence_reliability.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from mvs.evaluation import ReliabilityTable, find_scenes, sweep_reference
from mvs.inference import InferenceOptions, OnlineWTA, index_to_depth
from mvs.metrics.scores import THRESHOLDS
from mvs.model.checkpoint import load_model

RULES = {"max": None, "mass r=1": 1, "mass r=2": 2, "mass r=3": 3}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--per-kind", type=int, default=3)
    ap.add_argument("--num-depth", type=int, default=64)
    ap.add_argument("--num-src", type=int, default=4)
    ap.add_argument("--max-dim", type=int, default=640)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    model, _ = load_model(args.checkpoint)
    options = InferenceOptions(num_depth=args.num_depth, num_src=args.num_src)
    tables = {rule: ReliabilityTable() for rule in RULES}
    counts: dict[str, int] = {}
    used = []
    for folder in find_scenes([args.scenes]):
        kind = folder.name.split("_")[0]
        if counts.get(kind, 0) >= args.per_kind:
            continue
        counts[kind] = counts.get(kind, 0) + 1
        used.append(folder.name)
        wtas = {rule: OnlineWTA(options.refine_radius, r) for rule, r in RULES.items()}
        swept = sweep_reference(model, folder, options, args.max_dim, list(wtas.values()))
        for rule, wta in wtas.items():
            _, conf, _, refined = wta.result()
            conf = wta.mass() if RULES[rule] is not None else conf
            depth = index_to_depth(refined, swept.planes)[0].cpu().numpy()
            tables[rule].add(conf[0].float().cpu().numpy(), depth, swept.gt)
        print(f"{folder.name}: done", flush=True)
    edges = tables["max"].edges
    out = {"scenes": used, "num_depth": args.num_depth, "edges": list(edges), "rules": {}}
    for rule, table in tables.items():
        out["rules"][rule] = {"pixels": table.pixels.tolist(),
                              **{f"within_{round(100 * t)}": table.shares(t).tolist() for t in THRESHOLDS}}
        print(f"\n{rule}: monotonic within 1 % over bins of >= 100 px: {table.is_monotonic()}")
        print("| confidence | pixels % | < 1 % | < 2 % | < 5 % |\n|---|---|---|---|---|")
        total = table.pixels.sum()
        for b in range(len(edges) - 1):
            s = [table.shares(t)[b] for t in (0.01, 0.02, 0.05)]
            cells = " | ".join("-" if np.isnan(x) else f"{100 * x:.1f}" for x in s)
            print(f"| {edges[b]:.1f}–{min(edges[b + 1], 1.0):.1f} | {100 * table.pixels[b] / total:.1f} | {cells} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
