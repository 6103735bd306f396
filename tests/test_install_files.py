"""The three install descriptions agree: pyproject.toml (what nmsm needs), requirements-lock.txt
(the versions the suite and the book were checked with) and environment.yml (conda users).
A package missing from one of them, or a lock version outside a declared range, fails here."""
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
CONDA_ONLY = {"python", "pip"}          # conda's own entries, not Python requirements


def _pyproject():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in ("book", "test"):
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    return {canonicalize_name(r.name): r for r in reqs}


def _environment():
    env = yaml.safe_load((ROOT / "environment.yml").read_text())
    out = {}
    for entry in env["dependencies"]:
        items = entry["pip"] if isinstance(entry, dict) else [entry]
        for item in items:
            if item.startswith("-e"):
                continue
            item = item.split("::", 1)[-1]     # a conda channel prefix (opensim-org::opensim)
            r = Requirement(item.replace("=", "==", 1) if "=" in item and not any(
                op in item for op in ("==", ">=", "<=", "<", ">", "~=")) else item)
            if canonicalize_name(r.name) not in CONDA_ONLY:
                out[canonicalize_name(r.name)] = r
    return out


def _lock():
    pins = {}
    for n, line in enumerate((ROOT / "requirements-lock.txt").read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, version = line.partition("==")
        assert sep, f"requirements-lock.txt line {n}: not 'name==version': {line!r}"
        pins[canonicalize_name(name)] = version
    return pins


def test_environment_yml_lists_exactly_what_pyproject_requires():
    needed, conda = _pyproject(), _environment()
    assert sorted(set(needed) - set(conda)) == [], "missing from environment.yml"
    assert sorted(set(conda) - set(needed)) == [], "in environment.yml but not in pyproject.toml"
    for name, r in needed.items():
        assert conda[name].specifier == r.specifier, (name, str(conda[name]), str(r))


@pytest.mark.parametrize("name", sorted(_pyproject()))
def test_the_lock_pins_every_requirement_inside_its_range(name):
    pins, r = _lock(), _pyproject()[name]
    assert name in pins, f"{name} is required but not pinned in requirements-lock.txt"
    assert r.specifier.contains(pins[name], prereleases=True), \
        f"requirements-lock.txt pins {name}=={pins[name]}, outside {r.specifier}"
