"""How learn tells a user mistake: one line, never a traceback (learn imports nothing from ``sim``)."""

from __future__ import annotations


def first_line(e: BaseException, limit: int | None = None) -> str:
    """The first line of an exception's message (its type name when it has none), at most ``limit`` chars."""
    lines = str(e).strip().splitlines()
    text = lines[0] if lines else type(e).__name__
    return text if limit is None else text[:limit]
