"""Committed notebooks are clean sources: no outputs, no execution counts, the standard opening."""

import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
OPENING_SECTIONS = ("Objectives", "Time", "Prerequisites", "Simulator or real arm")


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_stripped(path):
    cells = json.loads(path.read_text())["cells"]
    dirty = [i for i, c in enumerate(cells) if c["cell_type"] == "code" and (c["outputs"] or c["execution_count"])]
    assert not dirty, f"{path.name}: cells {dirty} have outputs; strip them (jupyter nbconvert --clear-output --inplace)"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_opens_with_the_standard_sections(path):
    first = "".join(json.loads(path.read_text())["cells"][0]["source"])
    missing = [section for section in OPENING_SECTIONS if section not in first]
    assert not missing, f"{path.name}: the first cell lacks {missing}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_ends_with_exercises_and_troubleshooting(path):
    text = "".join("".join(c["source"]) for c in json.loads(path.read_text())["cells"])
    assert "## Exercises" in text and "## Troubleshooting" in text
