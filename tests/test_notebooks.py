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


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_every_lerobot_command_a_notebook_shows_writes_under_the_workspace(path):
    """A printed ``lerobot-train``/``lerobot-eval`` run as typed must not leave ``outputs/`` in the checkout."""
    import re

    text = "".join("".join(cell["source"]) for cell in json.loads(path.read_text())["cells"])
    commands = re.findall(r"lerobot-(?:train|eval) [^`]*?(?:\n(?!\s*-)|$)", text)
    folders = re.findall(r"--output_dir=(\S+)", text)
    assert all(folder.startswith(("workspace/", "<", "$", "{")) for folder in folders), folders
    for command in commands:
        if command.startswith("lerobot-eval") and "--output_dir" not in command:
            pytest.fail(f"lerobot-eval without --output_dir writes ./outputs/eval: {command.strip()[:120]}")
