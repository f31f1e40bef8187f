"""Shared bits of the project's commands: the entry-point wrapper and process facts they report."""

from __future__ import annotations

import os
import resource
import sys
from collections.abc import Callable

from stopnet.errors import StopNetError


def run_main(main: Callable[[], int]) -> None:
    """Run a command's ``main()`` and exit with its status; a StopNetError (bad input, a bad file, a
    config mismatch) is printed as one ``error: ...`` line with exit status 2, not a traceback."""
    try:
        status = main()
    except StopNetError as e:
        print(f"error: {e}", file=sys.stderr)
        status = 2
    sys.exit(status)


def rss_mb() -> float:
    """Resident set size of this process now [MiB] (Linux /proc; the peak from getrusage elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
