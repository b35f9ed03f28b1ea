"""Process helpers: worker processes for the commands that fan frames out (``synth``, ``prepare``), a Ctrl-C held
back over writes that must finish together (``train``'s epoch end, ``sct-viz render``'s frames), the test of what
counts as a Ctrl-C and its account (:data:`INTERRUPTS`, :func:`is_interrupt`, :func:`interrupt_message`), and the
allocator setting every command runs under (:func:`keep_freed_memory`)."""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import platform
import signal
import sys
import threading
from collections.abc import Iterator

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # <malloc.h>
_TRIM_ABOVE = 2**31 - 1  # bytes of free heap top that glibc may hand back (mallopt takes an int)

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


def interrupt_message(exc: BaseException) -> str:
    """The one-line account a command attached to the KeyboardInterrupt it re-raised (what it kept), else ""."""
    return " ".join(str(exc).split()) if exc.args and isinstance(exc, KeyboardInterrupt) else ""


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for the next allocation instead of handing it back to the kernel.

    glibc serves each block above its mmap threshold (128 KiB, rising to at most 32 MiB) with a fresh ``mmap``,
    unmaps it when freed, and trims its heap's free top beyond 128 KiB: the next tensor of that size page-faults
    each of its 4 KiB pages in again, and the kernel zeroes every one. A training step or a dense pseudo-GT frame
    allocates and frees tensors of 1 to 200 MB by the dozen, so these faults were an eighth of a tiny-preset training
    step on a CPU (docs/experiments.md). With ``mmap`` off and trimming only above 2 GiB of free top, freed blocks
    go back to malloc's free lists and the next step reuses them: the process holds its peak footprint, as
    PyTorch's CUDA caching allocator does. The commands' entry points call this once; the values computed do not
    change. Returns whether the setting took (False off glibc: other allocators keep their own policy).
    """
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(None)  # the running program's symbols, libc's among them
        return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_ABOVE))
    except (OSError, AttributeError):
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
