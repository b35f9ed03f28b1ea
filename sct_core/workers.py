"""Worker-process helpers shared by the commands that fan frames out over processes (``synth``, ``prepare``)."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Ignore Ctrl-C while worker processes start: forked or spawned, they inherit the ignored disposition (Python
    keeps an ignored SIGINT ignored), so a Ctrl-C, which the terminal sends to the whole process group, stops only
    the main process and no worker prints a KeyboardInterrupt traceback. A no-op off the main thread, where
    signal handlers cannot be set."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)
