"""Per-kind summary of an ``nr2 evaluate --json`` file (mean over scenes, figures in %), as a Markdown table.

Usage: python scripts/eval_by_kind.py docs/eval/heldout_synthetic.json
       python scripts/eval_by_kind.py docs/eval/heldout_320x256/       (every *.json in it, one scene each)
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

FIGURES = ("abs_rel", "abs_rel_capped", "within_1", "within_2", "within_5", "within_10")
HEADERS = ("abs rel %", "abs rel capped %", "< 1 %", "< 2 %", "< 5 %", "< 10 %")


def main() -> None:
    files = [f for a in sys.argv[1:] for f in (sorted(Path(a).glob("*.json")) if Path(a).is_dir() else [Path(a)])]
    data = {"scenes": [scene for f in files for scene in json.loads(f.read_text())["scenes"]]}
    groups: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for scene in data["scenes"]:
        kind = scene["name"].split("_")[0]
        for method, figures in scene["methods"].items():
            groups[kind][method].append(figures)
            groups["all"][method].append(figures)
    present = [(f, h) for f, h in zip(FIGURES, HEADERS, strict=True)
               if all(f in m for s in data["scenes"] for m in s["methods"].values())]  # older files lack some
    lines = ["| kind | method | scenes | " + " | ".join(h for _, h in present) + " |",
             "|---|---|---|" + "---|" * len(present)]
    for kind in sorted(groups, key=lambda k: (k == "all", k)):
        for method, rows in groups[kind].items():
            means = [100 * sum(r[f] for r in rows) / len(rows) for f, _ in present]
            lines.append(f"| {kind} | {method} | {len(rows)} | " + " | ".join(f"{m:.2f}" for m in means) + " |")
    sys.stdout.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
