"""Headless Chromium for screenshots of the app and for browser tests (playwright driving Debian's Chromium).

The flags keep Chromium off the network (this machine only reaches package registries) while leaving its software
WebGL (SwiftShader) on: without WebGL the app's GUI never shows.
"""

from __future__ import annotations

import shutil
import tempfile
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


def launch(playwright: object, width: int = 1400, height: int = 900) -> object:
    """A persistent headless Chromium context in a fresh profile folder (close it when done)."""
    if not Path(CHROMIUM).exists():
        raise FileNotFoundError(f"Chromium not found at {CHROMIUM} (scripts/setup.sh installs it)")
    return playwright.chromium.launch_persistent_context(  # type: ignore[attr-defined]
        tempfile.mkdtemp(prefix="sct-chromium-"),
        executable_path=CHROMIUM,
        headless=True,
        args=HEADLESS_ARGS,
        viewport={"width": width, "height": height},
    )
