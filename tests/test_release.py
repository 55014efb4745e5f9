"""The release's fixed points: one version source, a changelog entry for it, the licence and the
type marker shipped, and every data file of the package declared as package data."""

import re
from pathlib import Path

import pytest

import convitac
from convitac.version import __version__

tomllib = pytest.importorskip("tomllib")  # Python 3.11+; the package itself runs on 3.10
ROOT = Path(__file__).resolve().parents[1]


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_the_version_has_one_source():
    project = _pyproject()
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    attr = project["tool"]["setuptools"]["dynamic"]["version"]["attr"]
    assert attr == "convitac.version.__version__"
    assert convitac.__version__ == __version__
    assert re.fullmatch(r"\d+\.\d+\.\d+([ab]\d+|rc\d+)?", __version__)
    hard_coded = [
        p for p in (ROOT / "src").rglob("*.py")
        if p.name != "version.py" and f'"{__version__}"' in p.read_text()
    ]  # fmt: skip
    assert not hard_coded, hard_coded


def test_the_changelog_has_the_keep_a_changelog_form_and_this_version():
    text = (ROOT / "CHANGELOG.md").read_text()
    heads = re.findall(r"^## \[([^\]]+)\](?: - (\d{4}-\d{2}-\d{2}))?$", text, re.M)
    assert heads and heads[0][0] == "Unreleased"
    assert __version__ in [h[0] for h in heads]
    for kind in re.findall(r"^### (.+)$", text, re.M):
        assert kind in ("Added", "Changed", "Deprecated", "Removed", "Fixed", "Security"), kind


def test_licence_classifiers_and_type_marker():
    project = _pyproject()["project"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert project["license"] == {"file": "LICENSE"}
    assert "License :: OSI Approved :: MIT License" in project["classifiers"]
    assert "Typing :: Typed" in project["classifiers"]
    assert (ROOT / "src" / "convitac" / "py.typed").is_file()


def test_every_data_file_of_the_package_is_declared_package_data():
    """A new preset folder or data file that pyproject's globs miss would be left out of the
    wheel (the release check installs one and fails; this says which glob to add, fast)."""
    globs = _pyproject()["tool"]["setuptools"]["package-data"]["convitac"]
    pkg = ROOT / "src" / "convitac"
    data = [
        p.relative_to(pkg) for p in pkg.rglob("*")
        if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts
    ]  # fmt: skip
    missed = [str(p) for p in data if not any(p.match(g) for g in globs)]
    assert data and not missed, f"not in [tool.setuptools.package-data]: {missed}"
