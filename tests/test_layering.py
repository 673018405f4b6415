"""Layering and packaging: the onboard package ``flightd`` never imports the simulator ``sim`` or
the simulator extra (matplotlib, pymavlink), and the package metadata says so."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
#: top-level modules the onboard package must not import
FORBIDDEN = {"sim", "matplotlib", "pymavlink"}


def imported_modules(path: Path) -> set[str]:
    """Top-level names of every module ``path`` imports: ``import X``, ``from X import``, and
    ``importlib.import_module("X...")`` / ``__import__("X...")`` with a literal name."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name.partition(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.partition(".")[0])
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.add(node.args[0].value.partition(".")[0])
    return found


def test_no_module_of_the_onboard_package_imports_the_simulator_or_its_extra():
    modules = sorted((REPO / "flightd").rglob("*.py"))
    assert len(modules) > 20  # the walk found the package
    bad = {
        str(p.relative_to(REPO)): sorted(hits) for p in modules if (hits := imported_modules(p) & FORBIDDEN)
    }
    assert not bad, f"the onboard package imports the simulator side: {bad}"


def test_the_import_finder_sees_the_imports_it_looks_for(tmp_path):
    """The check above can fail: each way of importing is found."""
    src = tmp_path / "m.py"
    src.write_text(
        "import os\nimport sim.world\nfrom matplotlib import pyplot\n"
        "def f():\n    import importlib\n    return importlib.import_module('pymavlink.mavutil')\n"
        "from . import sibling\n"
    )
    assert imported_modules(src) == {"os", "sim", "matplotlib", "importlib", "pymavlink"}
    assert "sim" in imported_modules(REPO / "sim" / "scenario" / "runner.py")


def test_every_onboard_module_imports_without_the_simulator_extra():
    """In a fresh interpreter where matplotlib and pymavlink cannot be imported, every module
    under flightd/ still imports (what ``pip install .`` without ``[sim]`` gives)."""
    code = (
        "import sys, json, pkgutil, importlib\n"
        "for m in ('matplotlib', 'pymavlink'): sys.modules[m] = None\n"
        "import flightd\n"
        "names = [m.name for m in pkgutil.walk_packages(flightd.__path__, 'flightd.')]\n"
        "for n in names: importlib.import_module(n)\n"
        "print(json.dumps({'n': len(names), 'sim': 'sim' in sys.modules}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["n"] > 20 and got["sim"] is False


@pytest.fixture(scope="module")
def project() -> dict:
    with open(REPO / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]


def _names(reqs: list[str]) -> set[str]:
    import re

    return {re.split(r"[<>=!~\[;\s]", r, maxsplit=1)[0].lower() for r in reqs}


def test_the_daemon_alone_does_not_depend_on_the_simulator_extra(project):
    base = _names(project["dependencies"])
    assert not base & {"matplotlib", "pymavlink"}, base
    extras = project["optional-dependencies"]
    assert {"matplotlib", "pymavlink"} <= _names(extras["sim"])
    assert "flightd[sim]" in extras["test"]  # the README's `pip install -e '.[test]'` gets the simulator
    assert project["entry-points"]["flightd.commands"]["sim"] == "sim.scenario.runner:main"
