"""Every importer says "no such folder" for a source that does not exist (issue 11: the Strecha
importer said "not a folder" for the same case)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from nr2_cli.app import build_app


@pytest.mark.parametrize("kind", ["colmap", "middlebury", "strecha"])
def test_a_missing_source_is_no_such_folder(kind: str, tmp_path) -> None:
    missing = tmp_path / "not-here"
    res = CliRunner().invoke(build_app("import"), ["import", kind, str(missing), "--out", str(tmp_path / "o")])
    assert res.exit_code != 0
    assert f"{missing}: no such" in str(res.exception) and "folder" in str(res.exception)


@pytest.mark.parametrize("kind", ["colmap", "strecha"])
def test_a_file_given_for_a_folder_says_so(kind: str, tmp_path) -> None:
    src = tmp_path / "file.txt"
    src.write_text("x")
    res = CliRunner().invoke(build_app("import"), ["import", kind, str(src), "--out", str(tmp_path / "o")])
    assert "is a file, not a folder" in str(res.exception)
