"""Direction of dependency: stage modules import only what their stage needs (STYLE: stage functions are pure)."""

from __future__ import annotations

import ast
import os
import subprocess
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


def _huge_pages_of_a_tensor(env: dict[str, str]) -> tuple[str, int]:
    """THP_MEM_ALLOC_ENABLE after ``import sct_core`` in a fresh interpreter, and the kB of transparent huge pages
    its process holds after allocating a 200 MB tensor."""
    code = (
        "import os, sct_core, torch\n"
        "a = torch.ones(50_000_000)\n"
        "kb = [int(l.split()[1]) for l in open('/proc/self/smaps_rollup') if l.startswith('AnonHugePages')]\n"
        "print(os.environ['THP_MEM_ALLOC_ENABLE'], kb[0] if kb else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    flag, kb = out.split()
    return flag, int(kb)


def test_importing_sct_core_puts_large_cpu_tensors_on_huge_pages_unless_the_user_says_not() -> None:
    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    if not Path("/proc/self/smaps_rollup").exists() or not thp.exists() or "[never]" in thp.read_text():
        pytest.skip("no transparent huge pages on this machine (Linux with THP 'madvise' or 'always')")
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    flag, kb = _huge_pages_of_a_tensor(env)
    assert flag == "1" and kb >= 100_000
    flag, kb = _huge_pages_of_a_tensor({**env, "THP_MEM_ALLOC_ENABLE": "0"})
    assert flag == "0"
    if "[always]" not in thp.read_text():  # 'always' backs large mappings with huge pages whatever torch asks
        assert kb < 100_000
