"""Work shared by the tests of one run (not a test module).

``shared(kind, key, make)`` computes ``make()`` once per test run for every pytest-xdist worker:
the first worker to need it pickles it into the run's folder under the sha256 of ``kind`` and
``key`` (written to a private file and renamed into place whole, so a reader never sees half of
it; a worker that computed the same result meanwhile renames its identical copy over it), the
others load it. A derived law loads bit for bit (its
CasADi Functions serialize): the same evaluations and the same printed C. tests/conftest.py
sets the folder at the start of the run; without it (a test module imported outside pytest)
``make()`` runs every time.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

#: the run's folder of shared results (tests/conftest.py), None outside a pytest run
ROOT: Path | None = None


def _entry(kind: str, key: str) -> Path | None:
    if ROOT is None:
        return None
    digest = hashlib.sha256(f"{kind}\0{key}".encode()).hexdigest()[:32]
    return ROOT / f"{kind}-{digest}.pickle"


def load(kind: str, key: str):
    """What :func:`store` left under ``kind`` and ``key`` in this run, or None."""
    entry = _entry(kind, key)
    if entry is None or not entry.exists():
        return None
    with entry.open("rb") as f:
        return pickle.load(f)


def store(kind: str, key: str, value) -> None:
    """Keep ``value`` under ``kind`` and ``key`` for the run's workers (none outside a run)."""
    entry = _entry(kind, key)
    if entry is None:
        return
    fd, tmp = tempfile.mkstemp(prefix=f".{entry.name}.", dir=entry.parent)
    with os.fdopen(fd, "wb") as f:
        pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, entry)  # whole or not at all


def shared(kind: str, key: str, make: Callable[[], T]) -> T:
    """``make()``, computed once in this run for all workers (keyed by ``kind`` and ``key``)."""
    value = load(kind, key)
    if value is None:
        value = make()
        store(kind, key, value)
    return value


def per_run(fn: Callable[..., T]) -> Callable[..., T]:
    """``functools.cache`` of ``fn`` whose results are also :func:`shared` by the workers of the
    run (keyed by the function's module, name and the repr of its arguments)."""

    @functools.cache
    def wrapper(*args, **kwargs):
        key = repr((args, sorted(kwargs.items())))
        return shared(f"{fn.__module__}.{fn.__qualname__}", key, lambda: fn(*args, **kwargs))

    return functools.update_wrapper(wrapper, fn)


def compiled(files: dict[str, str], name: str, precision: str) -> Path:
    """The folder of a rendered controller (``files``) written and compiled (``lib<name>.so``)
    once per run for all workers, keyed by the sha256 of the files, the precision and $CC
    (built in a private folder and renamed into place whole; a concurrent identical build
    loses the rename and is dropped). Read it, never write into it."""
    from fxtgen.codegen.build import write_atomically

    if ROOT is None:  # outside a run: a folder of its own
        return write_atomically(files, Path(tempfile.mkdtemp(prefix="fxt-")) / name, True, name)
    key = hashlib.sha256(
        json.dumps([sorted(files.items()), precision, os.environ.get("CC")]).encode()
    ).hexdigest()[:32]
    (ROOT / "builds").mkdir(exist_ok=True)
    entry = ROOT / "builds" / key
    if not entry.exists():
        tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=entry.parent))
        write_atomically(files, tmp / name, True, name)
        try:
            os.rename(tmp, entry)
        except OSError:  # another worker got there first
            shutil.rmtree(tmp, ignore_errors=True)
    return entry / name
