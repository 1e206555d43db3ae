"""The cache of compiled closed-loop simulators, one entry per content (`campaign`, `sweep`,
`simulate --scenario` and every Dask worker compile each simulator once per machine).

Nothing in it is trusted by its name or place, since the default place is the shared temporary
folder (``$FXTGEN_SIM_CACHE``, default ``$TMPDIR/fxtgen-sim-<uid>``):

* the root is created 0700 and used only if it is a directory (not a symbolic link) owned by
  this user that nobody else can write into; anything else is refused (:class:`CacheError`);
* an entry is built in a private temporary folder and renamed into place whole; it records the
  sha256 of every file it holds (``entry.json``); it is used only if it is a private directory
  of this user, built from exactly this process's sources, and its library's bytes still hash
  to the recorded digest (read through a descriptor, the file loaded checked to be that same
  file); every path is opened without following symbolic links;
* no Python is ever read from the cache: the binding is executed from the text this process
  rendered, in memory (:func:`load`), and given the verified library.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path
from types import ModuleType

from fxtgen.errors import FxtError

#: Layout version of an entry (part of its folder name: older layouts are never read).
LAYOUT = "v2"
ENTRY = "entry.json"
_OPEN = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC


class CacheError(FxtError):
    """The simulator cache is not safe to load code from."""


def cache_root() -> Path:
    return Path(
        os.environ.get("FXTGEN_SIM_CACHE")
        or Path(tempfile.gettempdir()) / f"fxtgen-sim-{os.getuid()}"
    )


def _private(st: os.stat_result, path: Path, what: str, mask: int) -> None:
    """CacheError unless ``st`` (an lstat) is a directory of this user without ``mask`` bits."""
    advice = (
        f"remove it (rm -r {path}) or set FXTGEN_SIM_CACHE to a private folder"
        if what == "the simulator cache"
        else f"remove it (rm -r {path})"
    )
    if stat.S_ISLNK(st.st_mode):
        why = "is a symbolic link"
    elif not stat.S_ISDIR(st.st_mode):
        why = "is not a directory"
    elif st.st_uid != os.geteuid():
        why = f"is owned by uid {st.st_uid}, not by you (uid {os.geteuid()})"
    elif st.st_mode & mask:
        why = f"has mode {stat.S_IMODE(st.st_mode):04o}: other users could have put code in it"
    else:
        return
    raise CacheError(f"{what} {path} {why}: refusing to load code from it; {advice}")


def open_root() -> tuple[Path, int]:
    """(path, descriptor) of the cache root, created private if missing (see the module
    docstring); the caller closes the descriptor."""
    root = cache_root()
    root.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.mkdir(root, 0o700)
    except FileExistsError:
        pass
    _private(os.lstat(root), root, "the simulator cache", 0o022)
    fd = os.open(root, _OPEN | os.O_DIRECTORY)
    _private(os.fstat(fd), root, "the simulator cache", 0o022)  # the one opened
    return root, fd


def _digests(files: dict[str, str]) -> dict[str, str]:
    return {k: hashlib.sha256(v.encode()).hexdigest() for k, v in sorted(files.items())}


def library(key: str, name: str, files: dict[str, str], compile_sim) -> str:
    """The path to load ``lib<name>_sim.so`` of sources ``files`` (content key ``key``) from:
    an existing entry after verification, or a new one built by ``compile_sim(folder)``."""
    root, root_fd = open_root()
    try:
        entry = f"{key}-{LAYOUT}"
        try:
            st = os.lstat(entry, dir_fd=root_fd)
        except FileNotFoundError:
            _build(root, entry, name, files, compile_sim)
            st = os.lstat(entry, dir_fd=root_fd)
        return _verified(root / entry, st, root_fd, entry, name, files)
    finally:
        os.close(root_fd)


def _build(root: Path, entry: str, name: str, files: dict[str, str], compile_sim) -> None:
    """Compile into a private temporary folder, record the digests, rename it into place (a
    concurrent builder's identical entry wins the rename; ours is dropped)."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{entry}.", dir=root))  # 0700
    try:
        for fname, text in files.items():
            (tmp / fname).write_text(text)
        compile_sim(tmp, name)
        lib = f"lib{name}_sim.so"
        record = {
            "generated_by": "fxtgen",
            "sources": _digests(files),
            "library": {lib: hashlib.sha256((tmp / lib).read_bytes()).hexdigest()},
        }
        (tmp / ENTRY).write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
        for path in tmp.iterdir():  # private whatever the umask
            os.chmod(path, 0o700 if path.is_dir() else 0o600)
        try:
            os.rename(tmp, root / entry)
        except OSError:  # another process got there first (verified like any entry)
            if not os.path.lexists(root / entry):
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _read(name: str, dir_fd: int) -> tuple[int, bytes]:
    """(descriptor, bytes) of the regular file ``name`` in ``dir_fd``, not through a link."""
    fd = os.open(name, _OPEN, dir_fd=dir_fd)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid() or st.st_mode & 0o022:
            raise CacheError(f"{name} is not a regular file of yours that only you can write")
        chunks = []
        while chunk := os.read(fd, 1 << 20):
            chunks.append(chunk)
        return fd, b"".join(chunks)
    except BaseException:
        os.close(fd)
        raise


def _verified(
    path: Path, st: os.stat_result, root_fd: int, entry: str, name: str, files: dict[str, str]
) -> str:
    _private(st, path, "the simulator cache entry", 0o077)
    dir_fd = os.open(entry, _OPEN | os.O_DIRECTORY, dir_fd=root_fd)
    try:
        _private(os.fstat(dir_fd), path, "the simulator cache entry", 0o077)
        lib = f"lib{name}_sim.so"
        try:
            fd, raw = _read(ENTRY, dir_fd)
            os.close(fd)
            record = json.loads(raw)
            if record.get("sources") != _digests(files):
                raise CacheError("it was built from other sources")
            fd, data = _read(lib, dir_fd)
        except (OSError, ValueError, AttributeError, CacheError) as err:
            why = err.strerror if isinstance(err, OSError) else str(err)
            raise CacheError(
                f"the simulator cache entry {path} cannot be verified ({why}): "
                f"refusing to load it; remove it (rm -r {path})"
            ) from None
        try:
            if hashlib.sha256(data).hexdigest() != record.get("library", {}).get(lib):
                raise CacheError(
                    f"the simulator cache entry {path}: {lib} differs from the "
                    f"library built there (sha256): refusing to load it; remove "
                    f"it (rm -r {path})"
                )
            # loaded by its path (the dynamic loader knows a library by its path name: a
            # /proc/self/fd name, reused, would give an earlier library): the very file checked
            st, seen = os.stat(lib, dir_fd=dir_fd, follow_symlinks=False), os.fstat(fd)
            if (st.st_dev, st.st_ino) != (seen.st_dev, seen.st_ino):
                raise CacheError(
                    f"the simulator cache entry {path}: {lib} was replaced while "
                    "it was checked: refusing to load it"
                )
        finally:
            os.close(fd)
        return str(path / lib)
    finally:
        os.close(dir_fd)


def load(key: str, name: str, files: dict[str, str], compile_sim) -> tuple[ModuleType, object]:
    """(binding module, its ``Simulator``) of ``files``: ``<name>_sim.py`` executed from that
    text (never read from the cache), the library loaded from the verified cache entry."""
    module = ModuleType(f"fxtgen_sim_{name}_{key}")
    code = compile(files[f"{name}_sim.py"], f"<fxtgen simulator binding {name}_sim.py>", "exec")
    exec(code, module.__dict__)  # the binding this process rendered, not user text
    return module, module.Simulator(library(key, name, files, compile_sim))
