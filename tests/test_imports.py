"""Direction of dependency: stage modules import only what their stage needs (STYLE: stage functions are pure)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

import sct_core

CORE = Path(sct_core.__file__).parent
NUMERIC = {"numpy", "scipy", "cv2", "torch"}


def imported_top_level(path: Path) -> set[str]:
    """Top-level package names of every absolute import in a source file."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("module", ["bev", "depth", "flow", "geometry", "kitti"])
def test_stage_modules_import_only_numeric_libraries(module: str) -> None:
    allowed = NUMERIC | set(sys.stdlib_module_names)
    assert imported_top_level(CORE / f"{module}.py") <= allowed


def test_no_core_module_imports_the_viewer_stack() -> None:
    forbidden = {"viser", "open3d", "trimesh", "matplotlib", "sct_viz"}
    for path in CORE.rglob("*.py"):
        assert not imported_top_level(path) & forbidden, path
