"""Signal helpers: worker processes for the commands that fan frames out (``synth``, ``prepare``), a Ctrl-C held
back over writes that must finish together (``train``'s epoch end, ``sct-viz render``'s frames), and the test of
what counts as a Ctrl-C (:data:`INTERRUPTS`, :func:`is_interrupt`)."""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Iterator

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

INTERRUPTS = (KeyboardInterrupt, SystemError)
"""What a command's ``except`` takes for a Ctrl-C, to be confirmed by :func:`is_interrupt` (re-raise otherwise)."""


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is a Ctrl-C: a KeyboardInterrupt, or the SystemError CPython raises in its place when the
    interrupt lands in Python code that C code called (``os.fspath`` of a ``Path`` inside ``np.fromfile``: "returned a
    result with an exception set"), which chains the KeyboardInterrupt as its cause."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        if not isinstance(seen, SystemError):
            return False
        seen = seen.__cause__ or seen.__context__
    return False


def die_with_parent() -> None:
    """In a worker process's initializer: have the kernel kill the worker (SIGKILL) when its parent dies.

    A worker of a ``ProcessPoolExecutor`` waits on its call queue, whose write end it inherited: when the parent is
    killed outright (``kill -9``, the OOM killer) no EOF ever comes and the worker would live on, holding memory and
    cores. Linux's ``prctl(PR_SET_PDEATHSIG)`` sends the signal when the thread that started the worker ends; the
    pools here start their workers from the thread that runs them, which outlives the pool. A no-op off Linux and
    outside a multiprocessing child.

    The parent may die between the worker's start and this call, and then no signal comes: the worker checks the
    parent multiprocessing captured before the worker started (its pid, and a pipe that closes when it exits) and
    exits at once if that parent is gone.
    """
    parent = multiprocessing.parent_process()
    if parent is None or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)  # the running program's symbols, libc's among them
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return  # a libc without prctl: the worker keeps Python's own behaviour
    # Reparented: the parent died before prctl. Under forkserver the direct parent is the server, not the pool's
    # process, so a differing pid alone proves nothing; the pipe then decides.
    if os.getppid() != parent.pid and not parent.is_alive():
        os._exit(1)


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
