"""Watching a node the tests started as a user would: by what it says on stderr."""

from __future__ import annotations

import subprocess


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
