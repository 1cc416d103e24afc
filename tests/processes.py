"""Watching a node the tests started as a user would: by what it says on stderr."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path


def read_until(p: subprocess.Popen, text: str) -> str:
    """``p``'s stderr (text mode) up to and including the first line containing ``text``; fails, with what it
    said, if ``p`` ends first."""
    said = ""
    while True:
        line = p.stderr.readline()
        assert line, f"the process exited before it said {text!r}: {said[-2000:]}"
        said += line
        if text in line:
            return said


def thread_cpus(pid: int) -> set[str]:
    """Cpus_allowed_list of every thread of ``pid`` (a thread that ends meanwhile is skipped)."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            status = Path(f"/proc/{pid}/task/{tid}/status").read_text()
        except OSError:                        # a thread that ended meanwhile
            continue
        out.update(line.split()[1] for line in status.splitlines() if line.startswith("Cpus_allowed_list"))
    return out
