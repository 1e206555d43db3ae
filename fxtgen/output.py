"""Every place fxtgen writes, under one rule: it replaces only what it wrote, recognised by
content, never by a name.

A folder (a build, a campaign, a kept PIL run) is described by a :class:`Folder`: its manifest
(JSON: ``generated_by`` "fxtgen ...", ``files`` {name: sha256 of the bytes}) and the names of
the products fxtgen's own steps derive from those files (a compiled library). An existing folder
is replaced only if it is empty, or its manifest is fxtgen's and every entry in it is either a
listed file with the listed hash or a product; a file changed since fxtgen wrote it is replaced
only when forced; anything else is refused, naming it. :func:`write_folder` writes into a
temporary sibling (marked as fxtgen's while it is incomplete), then swaps it in with one atomic
exchange under a lock on the parent, so the target is at every instant the previous folder or
the new one.

A single file (a JSON report, a CSV trajectory, a plot, an FMU) is written by
:func:`write_file`: through a temporary file and a rename, replacing an existing file only if
its :class:`FileKind` recognises it as fxtgen's (an input of the command, such as the spec,
never is) or it is empty.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import hashlib
import json
import os
import shutil
import stat
import sys
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from fxtgen.errors import FxtError
from fxtgen.version import __version__

#: Infix of a temporary folder or file next to its target: ``.<name>.tmp-XXXXXXXX``.
TMP_INFIX = ".tmp-"
#: First file of every temporary folder, removed just before the swap: what makes a dead
#: writer's leftover recognisable as fxtgen's (a user's ``.<name>.tmp-keep/`` has none).
MARKER = ".fxtgen-incomplete"
MARKER_TEXT = b"fxtgen: an output folder being written (removed once it is complete)\n"
#: A manifest larger than this is not fxtgen's (it is read whole).
MANIFEST_BYTES = 16 << 20
_RENAME_EXCHANGE = 2  # renameat2 flag (Linux >= 3.15): swap two paths atomically


class OutputError(FxtError):
    """An output place that fxtgen must not or cannot write."""


def current_umask() -> int:
    """The process umask (read without changing it for longer than the call)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def manifest_files(files: Mapping[str, str | bytes]) -> dict[str, str]:
    """{name: sha256} of ``files`` (the ``files`` entry of a manifest)."""
    return {
        k: hashlib.sha256(v.encode() if isinstance(v, str) else v).hexdigest()
        for k, v in sorted(files.items())
    }


@dataclass(frozen=True)
class Folder:
    """How fxtgen recognises an output folder it wrote (see the module docstring).

    ``what`` names it in messages ("an fxtgen build of 'robot'"), ``noun`` the kind of folder
    ("build folder"); ``fields``: what its manifest must also say (e.g. the build's name);
    ``products``: names fxtgen's own steps derive from the listed files (``__pycache__`` with
    the bytecode of listed ``.py`` files always counts as one); ``option``: the command-line
    option choosing the place, ``force``: the one that replaces changed files (if any)."""

    what: str
    noun: str
    manifest: str = "manifest.json"
    fields: Mapping[str, object] = field(default_factory=dict)
    products: frozenset[str] = frozenset()
    option: str = "-o"
    force: str | None = None
    keeps_cmake: bool = False  # a user's CMake build tree inside it is kept (moved over)

    def kept(self, directory: Path) -> list[Path]:
        """The user's CMake build trees in ``directory`` that a rewrite keeps (``cmake -B
        build`` inside a build folder): real folders holding a ``CMakeCache.txt``."""
        if not self.keeps_cmake or not directory.is_dir():
            return []
        return [
            e
            for e in sorted(directory.iterdir())
            if e.is_dir() and not e.is_symlink() and (e / "CMakeCache.txt").is_file()
        ]

    def read_manifest(self, directory: Path) -> dict | None:
        """The manifest of ``directory`` if it is fxtgen's and says ``fields`` (else None)."""
        path = directory / self.manifest
        try:
            if path.is_symlink() or not path.is_file() or path.stat().st_size > MANIFEST_BYTES:
                return None
            data = json.loads(path.read_bytes())
        except (OSError, ValueError):
            return None
        if not (
            isinstance(data, dict)
            and str(data.get("generated_by", "")).startswith("fxtgen ")
            and isinstance(data.get("files"), dict)
            and all(
                isinstance(k, str) and isinstance(v, str) and "/" not in k
                for k, v in data["files"].items()
            )
            and all(data.get(k) == v for k, v in self.fields.items())
        ):
            return None
        return data

    def inspect(self, directory: Path) -> tuple[list[str], list[str]] | None:
        """(entries fxtgen did not write, listed files changed since) of ``directory``; None
        when it holds no manifest of this kind."""
        manifest = self.read_manifest(directory)
        if manifest is None:
            return None
        listed: dict[str, str] = manifest["files"]
        modules = {n[:-3] for n in listed if n.endswith(".py")}
        foreign, changed = [], []
        kept = set(self.kept(directory))
        for entry in sorted(directory.iterdir()):
            n = entry.name
            if entry in kept and n not in listed:
                continue
            if entry.is_symlink():
                foreign.append(n)
            elif n == self.manifest or (n in self.products and entry.is_file()):
                continue
            elif n in listed and entry.is_file():
                if sha256_of(entry) != listed[n]:
                    changed.append(n)
            elif (
                n == "__pycache__"
                and entry.is_dir()
                and all(
                    c.is_file()
                    and not c.is_symlink()
                    and c.suffix == ".pyc"
                    and c.name.split(".")[0] in modules
                    for c in entry.iterdir()
                )
            ):
                continue
            else:
                foreign.append(n + ("/" if entry.is_dir() else ""))
        return foreign, changed

    def refusal(self, target: Path, force: bool = False) -> str | None:
        """Why the existing ``target`` must not be replaced, and what to do (None: it may)."""
        why = self._refusal(target, force)
        if why and why[1] is None:
            return f"{why[0]}; move it away or choose another output folder ({self.option})"
        return why and f"{why[0]}; {why[1]}"

    def _refusal(self, target: Path, force: bool) -> tuple[str, str | None] | None:
        if target.is_symlink():
            return f"it is a symbolic link, not a {self.noun} fxtgen wrote", None
        if not target.exists():
            return None
        if not target.is_dir():
            return f"it is a file, not a {self.noun} fxtgen wrote", None
        if not any(target.iterdir()):
            return None
        found = self.inspect(target)
        if found is None:
            return (
                f"it has no {self.manifest} of {self.what}, so it holds somebody else's files"
            ), None
        foreign, changed = found
        if foreign:
            beside = (
                f" (a CMake build tree there is kept; put anything else beside it, e.g. "
                f"cmake -S {target} -B {target}-build)"
                if self.keeps_cmake
                else ""
            )
            return f"it holds files fxtgen did not write: {_some(foreign)}{beside}", None
        if changed and not force:
            one = len(changed) == 1
            how = (
                f"copy your edit elsewhere, then pass {self.force} to replace "
                f"{'it' if one else 'them'}"
                if self.force
                else f"copy your edit elsewhere, then remove {'it' if one else 'them'}"
            )
            return (
                f"{_some(changed)} {'was' if one else 'were'} changed since fxtgen wrote "
                f"{'it' if one else 'them'} (the sha256 differs from {self.manifest})"
            ), how
        return None

    def is_leftover(self, entry: Path) -> bool:
        """Whether ``entry`` is the temporary folder of a dead writer (marked as fxtgen's, or
        complete and wholly fxtgen's)."""
        if entry.is_symlink() or not entry.is_dir() or self.kept(entry):
            return False  # (a user's build tree caught mid-move is never removed)
        marker = entry / MARKER
        try:
            if not marker.is_symlink() and marker.is_file() and marker.read_bytes() == MARKER_TEXT:
                return True
        except OSError:
            return False
        found = self.inspect(entry)
        return found is not None and not found[0] and not found[1]


def _move_back(kept: list[Path], tmp: Path) -> None:
    """Put the user's folders moved into ``tmp`` back where they were."""
    for p in kept:
        if (tmp / p.name).exists() and not p.exists():
            os.rename(tmp / p.name, p)


def _some(names: list[str]) -> str:
    return ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")


@contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    """Exclusive flock on ``folder`` itself: one writer at a time swaps into it (released by
    the kernel when the holder dies, so a killed writer never wedges the next)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"fxtgen: waiting for another fxtgen writing into {folder}/", file=sys.stderr)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap the existing paths ``a`` and ``b`` (False: not supported here)."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    at_cwd = -100
    if renameat2(at_cwd, os.fsencode(a), at_cwd, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _swap_in(tmp: Path, target: Path) -> bool:
    """Put ``tmp`` at ``target``; afterwards ``tmp`` holds the previous folder (or is gone).
    Returns whether the swap was one atomic exchange.

    Where the kernel has no exchange: two renames, the previous folder parked at
    ``tmp-previous`` in between (a writer killed there leaves it for :func:`_restore`)."""
    if not target.exists():
        os.rename(tmp, target)
        return False
    if _exchange(tmp, target):
        return True
    parked = tmp.with_name(tmp.name + "-previous")
    os.rename(target, parked)
    os.rename(tmp, target)
    os.rename(parked, tmp)
    return False


def _restore(parent: Path, target: Path, folder: Folder) -> None:
    """Put back a previous folder parked by a two-rename swap that was killed halfway."""
    prefix = f".{target.name}{TMP_INFIX}"
    for parked in parent.iterdir():
        if (
            parked.name.startswith(prefix)
            and parked.name.endswith("-previous")
            and not target.exists()
            and folder.refusal(parked, force=True) is None
        ):
            os.rename(parked, target)


def _clean_leftovers(parent: Path, target: Path, folder: Folder) -> None:
    """Remove the temporaries of dead writers of ``target`` (every live writer holds the lock,
    so under it a marked temporary is a leftover); nothing that is not fxtgen's."""
    prefix = f".{target.name}{TMP_INFIX}"
    for entry in parent.iterdir():
        if (
            entry.name.startswith(prefix)
            and not entry.name.endswith("-previous")
            and folder.is_leftover(entry)
        ):
            shutil.rmtree(entry, ignore_errors=True)


def _check_parent(target: Path) -> Path:
    parent = target.parent
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"cannot write into {parent}: it is a file, not a folder")
    parent.mkdir(parents=True, exist_ok=True)
    longest = os.fsencode(f".{target.name}{TMP_INFIX}XXXXXXXX-previous")
    try:
        name_max = os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    if len(longest) > name_max:
        raise OutputError(
            f"the name {target.name!r} is too long for the file system of "
            f"{parent} (its temporaries need {len(longest)} bytes, the limit is "
            f"{name_max})"
        )
    return parent


def check_folder(target: str | os.PathLike, folder: Folder, force: bool = False) -> None:
    """:class:`OutputError` now if :func:`write_folder` would refuse ``target`` (so that a
    long command fails before its work, not after)."""
    target = Path(target)
    if target.parent.exists() and not target.parent.is_dir():
        raise OutputError(f"cannot write into {target.parent}: it is a file, not a folder")
    why = folder.refusal(target, force)
    if why:
        raise OutputError(f"refusing to replace {target}: {why}")


def seal(directory: Path, folder: Folder, **fields) -> None:
    """Write ``folder``'s manifest into ``directory`` listing every file in it (for a folder
    whose files a toolchain made, e.g. a kept PIL run: call it from the ``build`` step)."""
    names = [
        p.name
        for p in sorted(directory.iterdir())
        if p.is_file() and not p.is_symlink() and p.name not in (MARKER, folder.manifest)
    ]
    manifest = {
        "generated_by": f"fxtgen {__version__}",
        **folder.fields,
        **fields,
        "files": {n: sha256_of(directory / n) for n in names},
    }
    (directory / folder.manifest).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def write_folder(
    target: str | os.PathLike,
    files: Mapping[str, str | bytes],
    folder: Folder,
    *,
    build: Callable[[Path], object] | None = None,
    force: bool = False,
) -> Path:
    """Write ``files`` into a temporary sibling of ``target``, run ``build(tmp)`` (e.g. a
    compile), then swap it in (see the module docstring). ``files`` or ``build`` (by
    :func:`seal`) write the folder's manifest. ``force``: replace listed files changed since
    fxtgen wrote them (never a file fxtgen did not write)."""
    target = Path(target)
    parent = _check_parent(target)
    with _folder_lock(parent):
        _restore(parent, target, folder)
        _clean_leftovers(parent, target, folder)
        check_folder(target, folder, force)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}{TMP_INFIX}", dir=parent.absolute()))
        try:
            (tmp / MARKER).write_bytes(MARKER_TEXT)
            os.chmod(tmp, 0o777 & ~current_umask())
            for fname, data in files.items():
                if isinstance(data, str):
                    (tmp / fname).write_text(data)
                else:
                    (tmp / fname).write_bytes(data)
            if build is not None:
                build(tmp)
            (tmp / MARKER).unlink()
            check_folder(target, folder, force)  # a file added while this one was built
            kept = [p for p in folder.kept(target) if not (tmp / p.name).exists()]
            for p in kept:  # the user's CMake build trees move into the new folder
                os.rename(p, tmp / p.name)
            try:
                swapped = _swap_in(tmp, target)
            except BaseException:
                _move_back(kept, tmp)
                raise
            if swapped:
                why = folder.refusal(tmp, force)  # ... or in the instant before the exchange
                if why:
                    _exchange(tmp, target)
                    _move_back(kept, tmp)
                    raise OutputError(
                        f"refusing to replace {target}: {why} (added while "
                        "fxtgen wrote it; nothing was changed)"
                    )
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return target


# -- single files -----------------------------------------------------------------------------


@dataclass(frozen=True)
class FileKind:
    """A kind of single output file: ``what`` it is (in messages) and ``ours(path)``, whether
    the existing regular file ``path`` is one fxtgen wrote (judged by its content)."""

    what: str
    ours: Callable[[Path], bool]


def write_file(path: str | os.PathLike, data: bytes | str, kind: FileKind) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename
    (readers never see a half-written file); parent folders are created. The file gets the
    mode a plain open() would give it (0666 less the umask). An existing regular file is
    replaced only if it is empty or ``kind`` recognises it as fxtgen's; a path that is not a
    regular file (a device) is written into, never replaced; a symbolic link is followed (its
    target is what must be fxtgen's)."""
    path = check_file(path, kind)
    if isinstance(data, str):
        data = data.encode("utf-8")
    if path.exists() and not path.is_file():  # /dev/stdout, /dev/null: written, never replaced
        _write_into(path, data)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TMP_INFIX}")
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~current_umask())  # not mkstemp's private 0600
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def _write_into(path: Path, data: bytes) -> None:
    """Write ``data`` into a device or a FIFO. A FIFO is opened without waiting: one that
    nobody reads is an error (opening it for writing would wait for a reader for ever)."""
    fifo = stat.S_ISFIFO(path.stat().st_mode)
    try:
        fd = os.open(path, os.O_WRONLY | (os.O_NONBLOCK if fifo else 0))
    except OSError as err:
        why = "a FIFO that nobody reads" if err.errno == errno.ENXIO else err.strerror
        raise OutputError(f"cannot write {path}: {why}") from None
    os.set_blocking(fd, True)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def check_file(path: str | os.PathLike, kind: FileKind) -> Path:
    """The resolved ``path`` (through a symbolic link); :class:`OutputError` if
    :func:`write_file` would refuse it (so that a long command fails before its work)."""
    path = Path(path).resolve()
    if path.is_file() and path.stat().st_size and not kind.ours(path):
        raise OutputError(
            f"refusing to overwrite {path}: it is not {kind.what} written by "
            "fxtgen; remove it or choose another name"
        )
    return path


def _head(path: Path, size: int = 1 << 16) -> bytes:
    with open(path, "rb") as f:
        return f.read(size)


def _json_ours(path: Path) -> bool:
    """A JSON object whose ``generated_by`` is fxtgen's (every JSON file fxtgen writes)."""
    if path.stat().st_size > JSON_BYTES:
        return False
    try:
        data = json.loads(path.read_bytes())
    except ValueError:
        return False
    return isinstance(data, dict) and str(data.get("generated_by", "")).startswith("fxtgen ")


#: A JSON file larger than this is not recognised as fxtgen's (it would be parsed whole).
JSON_BYTES = 256 << 20
JSON = FileKind("a JSON file", _json_ours)
#: fxtgen's trajectory CSV (header ``t,y,y_d,...``) and campaign results (``index,seed,...``)
CSV = FileKind("a CSV file", lambda p: _head(p, 32).startswith((b"t,y,y_d,", b"index,seed,model,")))
#: fxtgen's plots carry ``Software: fxtgen`` in a PNG text chunk
PNG_SOFTWARE = "fxtgen"


def _png_ours(path: Path) -> bool:
    head = _head(path)
    return (
        head.startswith(b"\x89PNG\r\n\x1a\n")
        and b"tEXtSoftware\x00" + PNG_SOFTWARE.encode() in head
    )


PNG = FileKind("a PNG plot", _png_ours)
#: fxtgen's Markdown tables start with this comment line
MARKDOWN_MARK = "<!-- generated by fxtgen"
MARKDOWN = FileKind("a Markdown file", lambda p: _head(p, 64).startswith(MARKDOWN_MARK.encode()))
