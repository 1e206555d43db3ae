"""Progress on stderr (tqdm) for everything slower than about a second.

Shown only while stderr is a terminal and not after :func:`set_quiet` (the CLI's ``--quiet``);
the environment variable ``FXTGEN_PROGRESS=1`` forces it on (logs, tests), ``0`` off. stdout
never carries progress, so tables and JSON stay clean. Use from any module::

    from . import progress

    for k in progress.bar(range(n), "simulate", unit="sample"):
        ...
    with progress.stage("compile paper_example_a.c"):
        ...
    with progress.bar(total=len(points), desc="pointwise") as bar:
        ...
        bar.update()
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

from tqdm import tqdm

_quiet = False
#: seconds before anything is drawn: quick work stays silent
DELAY = 0.5


def set_quiet(quiet: bool = True) -> None:
    """Silence (or re-enable) every bar of this process."""
    global _quiet
    _quiet = quiet


def enabled() -> bool:
    """Whether bars are drawn now: FXTGEN_PROGRESS if set, else not quiet and stderr a tty."""
    forced = os.environ.get("FXTGEN_PROGRESS")
    if forced is not None:
        return forced not in ("", "0")
    return not _quiet and sys.stderr.isatty()


def bar(
    iterable: Iterable | None = None,
    desc: str = "",
    total: float | None = None,
    unit: str = "it",
    **kw,
) -> tqdm:
    """A tqdm bar on stderr (a no-op pass-through when progress is off); transient, drawn
    only once the work has taken DELAY seconds."""
    kw.setdefault("leave", False)
    kw.setdefault("delay", DELAY)
    return tqdm(
        iterable,
        desc=desc,
        total=total,
        unit=unit,
        file=sys.stderr,
        disable=not enabled(),
        dynamic_ncols=True,
        **kw,
    )


@contextmanager
def stage(desc: str) -> Iterator[None]:
    """One indivisible piece of work (a compile, a derivation stage): once it has taken DELAY
    seconds, its name and the time so far, redrawn every DELAY seconds until it ends."""
    with bar(total=1, desc=desc, bar_format="{desc}: {elapsed}") as b:
        done = threading.Event()
        ticker = threading.Thread(target=_tick, args=(b, done), daemon=True)
        if not b.disable:
            ticker.start()
        try:
            yield
        finally:
            done.set()
            if ticker.is_alive():
                ticker.join()
        b.update()


def note(msg: str) -> None:
    """One line of progress (a finished trial, a case) on stderr, under the same rule as the
    bars: only while progress is shown, and without breaking a bar that is drawn."""
    if enabled():
        tqdm.write(msg, file=sys.stderr)


def _tick(b: tqdm, done: threading.Event) -> None:
    while not done.wait(max(DELAY, 0.1)):
        b.refresh()
