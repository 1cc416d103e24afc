"""What every long-running node does to its own process at start.

:func:`return_large_blocks_to_the_os` fixes glibc's mmap threshold at its default (128 KiB). glibc
otherwise raises the threshold each time a large block is freed (up to 32 MiB), after which large
temporaries — a model check's sample batches, a multi-megabyte payload — come from the heap and stay
in the process's RSS after they are freed. With the threshold fixed they are mapped and unmapped, so
a node's memory returns to its working set after a burst. The hot paths allocate only small blocks.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger("sim.process")
_M_MMAP_THRESHOLD = -3          # mallopt parameter number (malloc.h)
MMAP_THRESHOLD = 128 * 1024


def return_large_blocks_to_the_os() -> bool:
    """Fix the mmap threshold (glibc only; elsewhere a no-op that returns False)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        ok = bool(libc is not None and libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    except (OSError, AttributeError):
        ok = False
    if not ok:
        log.debug("mallopt unavailable: large freed blocks may stay in RSS")
    return ok
