"""pyproject.toml (pip users) and environment.yml (conda users) must pin the same versions."""

import tomllib
from pathlib import Path

import yaml
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parent.parent


def pyproject_pins() -> dict[str, str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return {Requirement(dep).name.lower(): str(Requirement(dep)) for dep in project["dependencies"]}


def environment_pins() -> dict[str, str]:
    environment = yaml.safe_load((ROOT / "environment.yml").read_text())
    pip_section = next(item["pip"] for item in environment["dependencies"] if isinstance(item, dict))
    packages = [line for line in pip_section if not line.startswith("-e")]
    return {Requirement(line).name.lower(): str(Requirement(line)) for line in packages}


def test_every_dependency_is_pinned_exactly():
    loose = [pin for pin in pyproject_pins().values() if "==" not in pin]
    assert not loose, f"pin these with ==: {loose}"


def test_environment_yml_matches_pyproject():
    assert environment_pins() == pyproject_pins()


def test_environment_yml_uses_python_312_and_ffmpeg():
    dependencies = yaml.safe_load((ROOT / "environment.yml").read_text())["dependencies"]
    assert "python=3.12" in dependencies
    assert "ffmpeg" in dependencies


def test_python_version_file_selects_312():
    assert (ROOT / ".python-version").read_text().strip() == "3.12"


def test_the_openvla_environment_runs_the_python_pyproject_requires():
    """notebook 04b's OpenVLA-7B path installs the course there (``pip install --no-deps -e .``)."""
    from packaging.specifiers import SpecifierSet

    requires = SpecifierSet(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"])
    dependencies = yaml.safe_load((ROOT / "environment-openvla.yml").read_text())["dependencies"]
    python = next(item.removeprefix("python=") for item in dependencies if str(item).startswith("python="))
    assert f"{python}.0" in requires, f"environment-openvla.yml has python={python}; pyproject needs {requires}"
