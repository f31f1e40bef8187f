"""Shared bits of the project's commands: the entry-point wrapper, argument types, process facts.

The argument types (``positive_int``, ``positive_float``, ``int_in(lo, hi)``, ...) are argparse
``type=`` functions: a bad value is an argparse error naming the option (``argument --clip: must be
a finite number > 0, got '-0.1'``) and exit status 2, before any work starts.
"""

from __future__ import annotations

import argparse
import math
import os
import re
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


# ---------------------------------------------------------------------- argparse types
def _interval(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    """'>= 1', '> 0', 'in [0, 1)', ... for a message (integers as written, floats in %g)."""
    a, b = (v if v is None or isinstance(v, int) else f"{v:g}" for v in (lo, hi))
    if hi is None:
        return f"> {a}" if lo_open else f">= {a}"
    if lo is None:
        return f"< {b}" if hi_open else f"<= {b}"
    return f"in {'(' if lo_open else '['}{a}, {b}{')' if hi_open else ']'}"


def int_in(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in [lo, hi] (either bound None: unbounded)."""

    def parse(text: str) -> int:
        bounds = "" if lo is None and hi is None else " " + _interval(lo, hi, False, False)
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer{bounds}, got {text!r}") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be an integer{bounds}, got {text!r}")
        return value

    parse.__name__ = f"int_in({lo}, {hi})"
    return parse


def float_in(
    lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False
) -> Callable[[str], float]:
    """An argparse type: a finite number in [lo, hi] (``lo_open``/``hi_open`` exclude the bound)."""

    def parse(text: str) -> float:
        bounds = "" if lo is None and hi is None else " " + _interval(lo, hi, lo_open, hi_open)
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        low_bad = lo is not None and (value <= lo if lo_open else value < lo)
        high_bad = hi is not None and (value >= hi if hi_open else value > hi)
        if not math.isfinite(value) or low_bad or high_bad:
            raise argparse.ArgumentTypeError(f"must be a finite number{bounds}, got {text!r}")
        return value

    parse.__name__ = f"float_in({lo}, {hi})"
    return parse


positive_int = int_in(1)
non_negative_int = int_in(0)
seed_int = int_in(0, 2**64 - 1)  # what torch.manual_seed and numpy's SeedSequence both take
finite_float = float_in()
positive_float = float_in(0.0, lo_open=True)
non_negative_float = float_in(0.0)


def int_list(item: Callable[[str], int] = positive_int) -> Callable[[str], tuple[int, ...]]:
    """An argparse type: comma-separated integers, each checked by ``item`` (e.g. ``32,64,64``)."""

    def parse(text: str) -> tuple[int, ...]:
        parts = text.split(",")
        try:
            return tuple(item(p.strip()) for p in parts)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"{text!r}: each comma-separated value {e}") from None

    parse.__name__ = "int_list"
    return parse


def name_list(text: str) -> tuple[str, ...]:
    """An argparse type: comma-separated names, blanks dropped (``''`` is the empty tuple)."""
    return tuple(v.strip() for v in text.split(",") if v.strip())


_PLAIN_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]*")


def plain_name(text: str) -> str:
    """An argparse type: a plain name (letters, digits, ``_`` and ``-``; no path, no leading ``-``)."""
    if not _PLAIN_NAME.fullmatch(text) or len(text) > 100:
        raise argparse.ArgumentTypeError(
            f"must be a plain name of letters, digits, '_' and '-' (no path), got {text!r}"
        )
    return text
