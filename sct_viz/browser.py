"""Headless Chromium for screenshots of the app and for browser tests (playwright driving Debian's Chromium).

The flags keep Chromium off the network (this machine only reaches package registries) while leaving its software
WebGL (SwiftShader) on: without WebGL the app's GUI never shows.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
HEADLESS_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@contextmanager
def launch(playwright: object, width: int = 1400, height: int = 900) -> Iterator[object]:
    """A persistent headless Chromium context (a ``width`` x ``height`` viewport in CSS pixels) in a fresh profile
    folder under the temp dir; on leaving the ``with`` block the browser is closed and the folder (a few MB of
    caches and settings per launch) removed."""
    if not Path(CHROMIUM).exists():
        raise FileNotFoundError(f"Chromium not found at {CHROMIUM} (scripts/setup.sh installs it)")
    # ignore_cleanup_errors: a Chromium helper process can still be writing its crash folder as the browser exits.
    with tempfile.TemporaryDirectory(prefix="sct-chromium-", ignore_cleanup_errors=True) as profile:
        ctx = playwright.chromium.launch_persistent_context(  # type: ignore[attr-defined]
            profile,
            executable_path=CHROMIUM,
            headless=True,
            args=HEADLESS_ARGS,
            viewport={"width": width, "height": height},
        )
        try:
            yield ctx
        finally:
            ctx.close()  # type: ignore[attr-defined]
