"""Whether a process still exists, a process that ends with the one that started it, and the
scratch folders job processes keep by their pid."""

from __future__ import annotations

import os
import shutil
import signal
import socket
from pathlib import Path

PR_SET_PDEATHSIG = 1  # linux/prctl.h
try:  # looked up here, not in die_with_parent: it also runs between a fork and an exec, where no import may
    import ctypes

    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (ImportError, OSError, AttributeError):  # not Linux
    _prctl = None


def die_with_parent(parent: int, sig: int = signal.SIGTERM) -> None:
    """Have the kernel send this process `sig` when its parent ends, however it ends.

    A SIGTERM reaches a parent's children only if it lives to pass it on: `e4p serve`
    killed with SIGKILL (or by the out-of-memory killer) left its worker processes
    claiming jobs on their own, and a job process outlived its killed supervisor. With
    SIGTERM they stop as they do on a shutdown, releasing their claims. `parent` is the
    pid that started this one: if it ended before the signal was set, this ends now.
    Linux only; elsewhere nothing is set."""
    if _prctl is None or _prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        return
    if os.getppid() != parent:
        os.kill(os.getpid(), sig)


def gone(pid: int | None) -> bool:
    """Whether process `pid` no longer exists (None: no process to ask about)."""
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, under another user
        return False
    return False


def scratch_folder(scratch_dir: Path) -> Path:
    """This process's scratch folder: named by its host and pid, so `clean_scratch` can tell
    whether its owner has ended."""
    return scratch_dir / f"{socket.gethostname()}-{os.getpid()}"


def clean_scratch(scratch_dir: Path) -> None:
    """Remove the scratch folders this host's ended job processes left (a SIGKILL, the
    out-of-memory killer), and this process's own (its pid's last holder's); another host's
    folders are that host's to clean."""
    host = socket.gethostname()
    for entry in scratch_dir.iterdir() if scratch_dir.is_dir() else []:
        name, _, pid = entry.name.rpartition("-")
        if name == host and pid.isdigit() and (int(pid) == os.getpid() or gone(int(pid))):
            shutil.rmtree(entry, ignore_errors=True)
