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
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

from tqdm import tqdm

_quiet = False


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


def bar(iterable: Iterable | None = None, desc: str = "", total: float | None = None,
        unit: str = "it", **kw) -> tqdm:
    """A tqdm bar on stderr (a no-op pass-through when progress is off); transient."""
    return tqdm(iterable, desc=desc, total=total, unit=unit, file=sys.stderr,
                disable=not enabled(), leave=kw.pop("leave", False), dynamic_ncols=True, **kw)


@contextmanager
def stage(desc: str) -> Iterator[None]:
    """One indivisible piece of work (a compile, a derivation stage): its name while it runs."""
    with bar(total=1, desc=desc, bar_format="{desc}: {elapsed}") as b:
        yield
        b.update()
