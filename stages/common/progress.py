"""One progress helper for every stage.

On a terminal it draws a rich progress bar on stderr; otherwise (a Makefile, CI, a log file) it prints a
plain line every tenth of the way. ``dpsr --quiet`` turns both off. Each step of a progress loop is also
where a Ctrl-C that Python dropped is honoured (:func:`interrupt`).
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_enabled = True
_interrupted = False  # a Ctrl-C came: honoured at the next progress step, should its first raise be swallowed
_other_unraisable = sys.unraisablehook  # the hook :func:`handle_interrupts` passes everything else to


def interrupt(signum: int, frame: object) -> None:
    """SIGINT handler (the CLI installs it): KeyboardInterrupt now, and again at the next step of any progress
    loop, because Python drops an exception raised while a finaliser or weakref callback runs (as often
    happens while `dpsr depth`'s main process waits on its workers; docs/reliability.md)."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def clear_interrupt() -> None:
    global _interrupted
    _interrupted = False


def handle_interrupts() -> None:
    """Install :func:`interrupt` for SIGINT (in the main thread, unless the caller ignores Ctrl-C), and keep
    Python from printing a traceback for the KeyboardInterrupt a finaliser drops (it is honoured later)."""
    global _other_unraisable
    clear_interrupt()
    in_main_thread = threading.current_thread() is threading.main_thread()  # only it may set signal handlers
    if in_main_thread and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, interrupt)
    if sys.unraisablehook is not _unraisable:
        _other_unraisable, sys.unraisablehook = sys.unraisablehook, _unraisable


def _unraisable(unraisable) -> None:
    if not issubclass(unraisable.exc_type, KeyboardInterrupt):
        _other_unraisable(unraisable)


def _honouring_interrupts(items: Iterable[T]) -> Iterator[T]:
    iterator = iter(items)
    try:
        for item in iterator:
            if _interrupted:
                raise KeyboardInterrupt
            yield item
    finally:
        close = getattr(iterator, "close", None)
        if close is not None:
            close()  # now, not when the traceback is freed: a generator's own cleanup (a worker pool) runs first


def set_enabled(enabled: bool) -> None:
    """Turn progress output on or off for the whole process (the CLI's ``--quiet``)."""
    global _enabled
    _enabled = enabled


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Yield ``items`` while reporting progress on stderr."""
    if total is None:
        total = len(items) if hasattr(items, "__len__") else None  # type: ignore[arg-type]
    items = _honouring_interrupts(items)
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
