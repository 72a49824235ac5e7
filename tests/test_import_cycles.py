"""benchmarks/import_cycles.py: weathergen's modules and subpackages import each other in one
direction only (the two circles of issue 29, datasets <-> depth <-> imageio through DatasetError
and sampling <-> effects through the parameter dataclasses, stay gone).

The script is a script (``benchmarks/`` is a folder of scripts), so that folder goes on
``sys.path``. Imports inside function bodies count as much as those at the top.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import import_cycles  # noqa: E402  (benchmarks/ is a folder of scripts, not a package)


def test_weathergen_errors_is_a_leaf():
    graph = import_cycles.module_graph(ROOT / "weathergen")
    assert "weathergen.errors" in graph and graph["weathergen.errors"] == set()


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = tmp_path / "pkg" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return tmp_path / "pkg"


def test_a_cycle_through_a_function_level_import_is_found(tmp_path):
    pkg = _package(
        tmp_path,
        {
            "__init__.py": "",
            "a.py": "from pkg.sub.b import thing\n",
            "sub/__init__.py": "",
            "sub/b.py": "def f():\n    from pkg import a\n    return a\nthing = 1\n",
        },
    )
    graph = import_cycles.module_graph(pkg)
    assert graph["pkg.a"] == {"pkg.sub.b"} and graph["pkg.sub.b"] == {"pkg.a"}
    assert import_cycles.cycles(import_cycles.grouped(graph)) == [["pkg.a", "pkg.sub"]]
    assert import_cycles.cycles(graph) == [["pkg.a", "pkg.sub.b"]]


def test_imports_inside_one_subpackage_are_no_cycle_of_packages(tmp_path):
    pkg = _package(
        tmp_path,
        {
            "__init__.py": "",
            "sub/__init__.py": "from pkg.sub.b import thing\n",
            "sub/b.py": "from . import c\nthing = c\n",
            "sub/c.py": "import pkg.leaf\n",
            "leaf.py": "import os\n",
        },
    )
    graph = import_cycles.module_graph(pkg)
    assert graph["pkg.sub"] == {"pkg.sub.b"} and graph["pkg.sub.b"] == {"pkg.sub.c"}
    assert import_cycles.grouped(graph)["pkg.sub"] == {"pkg.leaf"}
    assert import_cycles.cycles(import_cycles.grouped(graph)) == []


def test_the_script_exits_1_naming_the_cycle(tmp_path, monkeypatch, capsys):
    _package(tmp_path, {"__init__.py": "", "a.py": "import pkg.b\n", "b.py": "import pkg.a\n"})
    monkeypatch.setattr(import_cycles, "ROOT", tmp_path)
    assert import_cycles.main(["--package", "pkg"]) == 1
    assert "pkg.a -> pkg.b; pkg.b -> pkg.a" in capsys.readouterr().out
    assert import_cycles.main(["--package", "pkg"]) == 1


LAYERS = ("runkit", "weathergen", "enhance", "paper")  # each may import only those before it


@pytest.mark.parametrize("package", LAYERS)
def test_no_package_has_an_import_cycle_between_modules_or_subpackages(package):
    graph = import_cycles.module_graph(ROOT / package)
    assert import_cycles.cycles(import_cycles.grouped(graph)) == []
    assert import_cycles.cycles(graph) == []


@pytest.fixture(scope="module")
def layer_imports() -> dict[str, set[str]]:
    return import_cycles.package_imports(ROOT, LAYERS)


@pytest.mark.parametrize("package", LAYERS)
def test_imports_between_the_packages_point_one_way(package, layer_imports):
    above = set(LAYERS[LAYERS.index(package) + 1 :])
    assert not layer_imports[package] & above
