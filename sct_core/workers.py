"""Signal helpers: worker processes for the commands that fan frames out (``synth``, ``prepare``), and a Ctrl-C held
back over writes that must finish together (``train``'s epoch end, ``sct-viz render``'s frames)."""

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


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Hold Ctrl-C back for the body and raise it (KeyboardInterrupt) once the body is done.

    For writes and the bookkeeping of what they wrote (train: metrics line, checkpoint.pt and model.pt of an epoch;
    render: a frame's last image and its record), so that a Ctrl-C never lands between them. A handler is swapped in
    rather than the signal masked, since another thread (Open3D's, torch's) could take a masked signal and trip
    Python's flag anyway. Only the main thread may set handlers: elsewhere the body runs unprotected.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)
    if caught:
        raise KeyboardInterrupt
