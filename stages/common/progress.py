"""One progress helper for every stage.

On a terminal it draws a rich progress bar on stderr; otherwise (a Makefile, CI, a log file) it prints a
plain line every tenth of the way. ``dpsr --quiet`` turns both off.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_enabled = True


def set_enabled(enabled: bool) -> None:
    """Turn progress output on or off for the whole process (the CLI's ``--quiet``)."""
    global _enabled
    _enabled = enabled


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Yield ``items`` while reporting progress on stderr."""
    if total is None:
        total = len(items) if hasattr(items, "__len__") else None  # type: ignore[arg-type]
    if not _enabled:
        yield from items
        return
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
        with Progress(*columns, console=Console(stderr=True), transient=False) as bar:
            task = bar.add_task(description, total=total)
            for item in items:
                yield item
                bar.advance(task)
        return
    # Plain lines every tenth of the way, but no more than one a second, so short jobs stay quiet.
    start = last = time.perf_counter()
    step = max(1, (total or 10) // 10)
    done = 0
    for item in items:
        yield item
        done += 1
        now = time.perf_counter()
        if (done % step == 0 or done == total) and now - last >= 1.0:
            last = now
            of = f"/{total}" if total else ""
            print(f"{description}: {done}{of} ({now - start:.1f} s)", file=sys.stderr, flush=True)
