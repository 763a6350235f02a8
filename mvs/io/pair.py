"""MVSNet ``pair.txt``: the view selection.

Layout: the number of views, then per view a line with its id and a line
``k id score id score ...`` listing its source views, best first.
"""

from __future__ import annotations

import os
from pathlib import Path

from mvs.errors import SceneError

PairList = dict[int, list[tuple[int, float]]]
"""reference id -> [(source id, score), ...], best first."""


PairLines = dict[int, tuple[int, int]]
"""reference id -> (line number of the reference id, line number of its source list), 1-based."""


def read_pair(path: str | os.PathLike) -> PairList:
    """Read ``pair.txt`` (structure only; ids are checked against the scene by the scene loader).

    Raises:
        SceneError: naming the file, the line and what is wrong.
    """
    return read_pair_with_lines(path)[0]


def read_pair_with_lines(path: str | os.PathLike) -> tuple[PairList, PairLines]:
    """Read ``pair.txt`` and say on which lines each reference and its source list stand.

    The line numbers let the scene loader name the line of an id that is not a view of the scene.

    Raises:
        SceneError: naming the file, the line and what is wrong (bad numbers, wrong counts,
            a reference listed twice, a view listing itself or one source twice).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read pair file ({exc})") from exc
    rows = [(i + 1, ln.split()) for i, ln in enumerate(lines) if ln.strip()]
    if not rows:
        raise SceneError(f"{path}: empty pair file")

    def as_int(tok: str, n: int, what: str) -> int:
        try:
            return int(tok)
        except ValueError:
            raise SceneError(f"{path}:{n}: {what} must be an integer, got {tok!r}") from None

    n0, head = rows[0]
    if len(head) != 1:
        raise SceneError(f"{path}:{n0}: expected the number of views alone on the first line, got {' '.join(head)!r}")
    count = as_int(head[0], n0, "view count")
    if count < 0:
        raise SceneError(f"{path}:{n0}: view count must be >= 0, got {count}")
    if len(rows) != 1 + 2 * count:
        raise SceneError(
            f"{path}: header (line {n0}) says {count} views, so {1 + 2 * count} non-empty lines are expected, "
            f"got {len(rows)}"
        )
    pairs: PairList = {}
    where: PairLines = {}
    for v in range(count):
        n_ref, ref_tokens = rows[1 + 2 * v]
        n_src, src_tokens = rows[2 + 2 * v]
        if len(ref_tokens) != 1:
            raise SceneError(f"{path}:{n_ref}: expected a single reference id, got {' '.join(ref_tokens)!r}")
        ref = as_int(ref_tokens[0], n_ref, "reference id")
        if ref in pairs:
            raise SceneError(f"{path}:{n_ref}: reference id {ref} appears twice (first on line {where[ref][0]})")
        k = as_int(src_tokens[0], n_src, "source count")
        if k < 0 or len(src_tokens) != 1 + 2 * k:
            raise SceneError(
                f"{path}:{n_src}: says {k} source views, so {1 + 2 * k} values are expected, got {len(src_tokens)}"
            )
        sources: list[tuple[int, float]] = []
        for j in range(k):
            src = as_int(src_tokens[1 + 2 * j], n_src, "source id")
            try:
                score = float(src_tokens[2 + 2 * j])
            except ValueError:
                raise SceneError(f"{path}:{n_src}: score must be a number, got {src_tokens[2 + 2 * j]!r}") from None
            if src == ref:
                raise SceneError(f"{path}:{n_src}: view {ref} lists itself as a source view")
            if any(s == src for s, _ in sources):
                raise SceneError(f"{path}:{n_src}: view {ref} lists source view {src} twice")
            sources.append((src, score))
        pairs[ref] = sources
        where[ref] = (n_ref, n_src)
    return pairs, where


def format_pair(pairs: PairList) -> str:
    """The text of a pair file."""
    out = [str(len(pairs))]
    for ref in sorted(pairs):
        out.append(str(ref))
        srcs = pairs[ref]
        out.append(" ".join([str(len(srcs))] + [f"{s} {score:.4f}" for s, score in srcs]))
    return "\n".join(out) + "\n"


def write_pair(path: str | os.PathLike, pairs: PairList) -> None:
    """Write a pair file atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(format_pair(pairs))
    os.replace(tmp, path)
