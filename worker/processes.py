"""Whether a process still exists, and the scratch folders job processes keep by their pid."""

from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path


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
