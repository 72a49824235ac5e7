"""benchmarks/mutate.py's list stays in step with the code and the tests it names.

`make mutate` takes ~20 minutes, so a mutant whose snippet no longer matches its file, or
whose test was renamed, would show only there (as an error, not a survivor). This checks the
whole list in a second: every snippet once in its file, every named test file there, and every
named test function defined in it."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import mutate  # noqa: E402


def _test_functions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}


@pytest.mark.parametrize("m", mutate.MUTATIONS, ids=lambda m: m.name)
def test_each_mutant_applies_once_and_names_tests_that_exist(m):
    mutate.check_list([m], ROOT)  # the check make mutate starts with: the snippet once
    assert m.old != m.new and m.tests
    for node in m.tests:
        file, _, name = node.partition("::")
        assert (ROOT / file).is_file(), node
        if name:
            assert name.split("[")[0] in _test_functions(ROOT / file), node


def test_mutant_names_are_unique():
    names = [m.name for m in mutate.MUTATIONS]
    assert len(names) == len(set(names))
