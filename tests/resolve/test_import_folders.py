"""Which folders an import may reach (E105), and what the message says about them."""

from __future__ import annotations

from pathlib import Path

import pytest

from compodsl.errors import Diagnostic, SourceMap
from compodsl.resolve import PROJECT_FILE, Loader, find_project_root


def _escape_diagnostic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, *, marked: bool,
                       libs: list[Path]) -> list[Diagnostic]:
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "a.compo").write_text("compodsl 1\nlet size = 0.2\n")
    spec = tmp_path / "specs" / "x.compo"
    spec.parent.mkdir()
    spec.write_text('compodsl 1\nimport "../lib/a.compo" as a\n')
    if marked:
        (spec.parent / PROJECT_FILE).write_text("[library]\npath = []\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("COMPODSL_PATH", raising=False)
    loader = Loader(lib_paths=libs, sources=SourceMap())
    loader.load(Path("specs/x.compo"))
    return [d for d in loader.diagnostics if d.code == "E105"]


def test_an_import_outside_an_unmarked_spec_folder_says_how_to_make_a_project(tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    if find_project_root(tmp_path / "specs" / "x.compo") != tmp_path / "specs":
        pytest.skip(f"a {PROJECT_FILE} above {tmp_path} makes it part of another project")
    (d,) = _escape_diagnostic(tmp_path, monkeypatch, marked=False, libs=[])
    assert d.message == ('import "../lib/a.compo" leaves the spec\'s own folder (specs: no compodsl.toml above it '
                         "marks a project)")
    assert d.hint == ("put a compodsl.toml in a folder above both files to make it the project, or add the "
                      "library's folder (lib) with --lib / COMPODSL_PATH")


def test_an_import_outside_a_project_names_it_and_the_library_folders(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    other = tmp_path / "other"
    other.mkdir()
    (d,) = _escape_diagnostic(tmp_path, monkeypatch, marked=True, libs=[other])
    assert d.message == ('import "../lib/a.compo" leaves the project (specs, marked by its compodsl.toml) '
                         "and the library folders (other)")
    assert d.hint is not None and d.hint.startswith("move the library inside the project, or add its folder (lib)")


def test_the_library_folder_lets_the_import_through(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert _escape_diagnostic(tmp_path, monkeypatch, marked=False, libs=[tmp_path / "lib"]) == []
