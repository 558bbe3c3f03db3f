"""issue 18 item 14: the licence and the citation agree with the package metadata."""

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT.parent / "shared" / "paper.txt"


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _cff_field(text: str, key: str) -> str:
    m = re.search(rf"^{key}:\s*(.+)$", text, re.MULTILINE)
    assert m, f"CITATION.cff has no top-level {key!r}"
    return m.group(1).strip().strip('"')


def test_license_file_matches_pyproject():
    declared = _pyproject()["license"]["text"]
    licence = (ROOT / "LICENSE").read_text()
    assert licence.splitlines()[0] == f"{declared} License"
    assert "Permission is hereby granted, free of charge" in licence  # the MIT grant


def test_citation_names_the_version_licence_and_the_paper():
    cff = (ROOT / "CITATION.cff").read_text()
    assert _cff_field(cff, "cff-version").startswith("1.2")
    assert _cff_field(cff, "version") == _pyproject()["version"]
    assert _cff_field(cff, "license") == _pyproject()["license"]["text"]
    titles = re.findall(r'^\s+title:\s*"(.+)"$', cff, re.MULTILINE)
    if not PAPER.is_file():
        pytest.skip("../shared/paper.txt absent")
    paper_title = next(line.strip() for line in PAPER.read_text().splitlines() if line.strip())
    assert paper_title in titles
