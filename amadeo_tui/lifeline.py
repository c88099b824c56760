"""Child processes that cannot outlive their parent, tied to it by a pipe that closes
for real when either side dies.

A fork copies every descriptor of the parent, so a child forked naively holds both
ends of its own pipe (and of every pipe its parent had): neither side ever reads
end-of-file when the other dies, and a child whose parent was killed runs on. Here:

* every lifeline end a process holds (the one to its parent, those to its children)
  is listed in ``_ENDS``; a new child closes all of them but its own, so each lifeline
  has exactly one end on each side in the whole process tree, and ``recv`` or
  ``poll`` on it sees end-of-file the moment the other side is gone, SIGKILL included
  (multiprocessing's own sentinel pipes are not lifelines: a grandchild may hold its
  parent's, so nothing here waits on a sentinel);
* the child asks the kernel for SIGTERM when its parent dies (Linux
  ``PR_SET_PDEATHSIG``; elsewhere a thread that watches ``os.getppid()`` every
  ``WATCH_S``), and exits at once if the parent died before it could ask;
* the child ignores the terminal's SIGINT and SIGHUP (they reach the whole process
  group; the parent handles them and ends its children through the pipe) and takes
  SIGTERM's default (end now) unless its target sets a handler of its own.

``PR_SET_PDEATHSIG`` fires when the *thread* that forked the child ends: fork from a
thread that lives as long as the process (the main thread, as everything here does).
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess

WATCH_S = 0.1
"""Where the kernel cannot signal a parent's death: how often a child looks, s."""
_PR_SET_PDEATHSIG = 1

_ENDS: list[Connection] = []
"""This process's lifeline ends: to its parent and to its children."""


def start(
    target: Callable[..., None], args: tuple[object, ...], name: str, *, daemon: bool = False
) -> tuple[BaseProcess, Connection]:
    """Start ``target(conn, *args)`` in a child process tied to this one; returns the
    process and this side's end of the pipe (``conn`` is the child's). ``daemon``: a
    child with no children of its own, which this process's normal exit ends too."""
    # fork where there is one: spawn would re-run the caller's __main__ (a script
    # without a main guard would start itself again).
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    ours, theirs = ctx.Pipe()
    process = ctx.Process(
        target=_enter, args=(os.getpid(), ours, theirs, target, args), name=name, daemon=daemon
    )
    process.start()
    theirs.close()
    _ENDS.append(ours)
    return process, ours


def release(conn: Connection) -> None:
    """Close this side of a lifeline (the child sees end-of-file)."""
    with contextlib.suppress(ValueError):
        _ENDS.remove(conn)
    conn.close()


def exit_description(process: BaseProcess) -> str:
    """How a child ended, in words: 'exit code 1', 'killed by SIGKILL', 'running'."""
    code = process.exitcode
    if code is None:
        return "running"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
        return f"killed by signal {-code}"
    return f"exit code {code}"


def _enter(
    parent: int,
    ours: Connection,
    theirs: Connection,
    target: Callable[..., None],
    args: tuple[object, ...],
) -> None:
    """The child's first steps, then its target."""
    ours.close()
    for end in _ENDS:  # the parent's other lifelines are not this child's
        end.close()
    _ENDS[:] = [theirs]
    for name in ("SIGINT", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with(parent)
    target(theirs, *args)


def die_with(parent: int) -> None:
    """SIGTERM to this process when ``parent`` is gone (at once if it already is)."""
    if not _ask_kernel():
        threading.Thread(target=_watch, args=(parent,), name="amadeo-lifeline", daemon=True).start()
    if os.getppid() != parent:  # it died before the kernel was asked
        os.kill(os.getpid(), signal.SIGTERM)


def _ask_kernel() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(WATCH_S)
    os.kill(os.getpid(), signal.SIGTERM)
