"""docs/MAP.md stays true: every module it names exists, and every module of runkit, weathergen
and enhance is named in its package's section (a new module means a line in the map)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAP = REPO / "docs" / "MAP.md"
PACKAGES = ("runkit", "weathergen", "enhance")


def sections() -> dict[str, str]:
    """The map's text per package: from its '## <package>/' heading to the next heading."""
    parts = re.split(r"^## ", MAP.read_text(), flags=re.M)
    return {p.split("/", 1)[0]: p for p in parts[1:] if "/" in p.split("\n", 1)[0]}


def modules(package: str) -> list[Path]:
    root = REPO / package
    return sorted(
        p.relative_to(root)
        for p in root.rglob("*.py")
        if p.name not in ("__init__.py", "__main__.py")
    )


@pytest.mark.parametrize("package", PACKAGES)
def test_every_module_is_on_the_map(package):
    text = sections()[package]
    words = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text))
    missing = [str(m) for m in modules(package) if m.stem not in words]
    folders = {m.parts[0] for m in modules(package) if len(m.parts) > 1}
    missing += [f"{f}/" for f in sorted(folders) if f"{f}/" not in text]
    assert not missing, f"docs/MAP.md's {package}/ section does not name {missing}"


@pytest.mark.parametrize("package", PACKAGES)
def test_every_file_on_the_map_exists(package):
    text = sections()[package]
    names = {m.name for m in modules(package)}
    folders = {m.parts[0] for m in modules(package) if len(m.parts) > 1}
    gone = [n for n in re.findall(r"\b(\w+\.py)\b", text) if n not in names]
    gone += [f for f in re.findall(r"^\s{4}(\w+)/", text, flags=re.M) if f not in folders]
    assert not gone, f"docs/MAP.md's {package}/ section names {gone}, which do not exist"


def test_the_map_covers_each_package():
    assert set(PACKAGES) <= set(sections()), sorted(sections())
