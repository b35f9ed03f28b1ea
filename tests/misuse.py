"""Checks shared by the misuse tests: a refusal is exit status 2 and one line naming the culprit, and the inputs
are byte for byte what they were."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import pytest


def snapshot(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``folder``."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def fails(
    run: Callable[[list[str]], int], prog: str, argv: list[str], capsys: pytest.CaptureFixture[str], *named: str
) -> str:
    """``run(argv)`` (``prog``'s in-process entry point): exit status 2, one line on stderr starting
    ``PROG: error:`` and holding every string of ``named``, no traceback. Returns that line."""
    capsys.readouterr()  # what earlier commands printed
    status = run(argv)
    err = capsys.readouterr().err
    assert status == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    for text in named:
        assert text in lines[0], (text, lines[0])
    return lines[0]
