"""`fxtgen init NAME`: a new folder with a commented starter spec, a main.c that runs the
generated controller against the plant, and a Makefile (docs/getting-started.md)."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from fxtgen.errors import FxtError
from fxtgen.spec.names import controller_name_problem
from fxtgen.spec.schema import name_problem
from fxtgen.templating import environment
from fxtgen.version import __version__

#: the files written: name in the folder -> template
FILES = {
    "{name}.yaml": "starter_spec.yaml.j2",
    "main.c": "starter_main.j2",
    "Makefile": "starter_Makefile.j2",
}


def starter_files(name: str) -> dict[str, str]:
    """The starter's files (relative path -> text) for controller ``name``."""
    why = name_problem(name, c_only=True) or controller_name_problem(name)
    if why:
        raise FxtError(f"init: NAME: {why}")
    env = environment()
    context = {"name": name, "NAME": name.upper(), "version": __version__}
    return {
        path.format(name=name): env.get_template(template).render(context)
        for path, template in FILES.items()
    }


def cmd_init(args) -> int:
    target = Path(args.output) if args.output else Path(args.name)
    files = starter_files(args.name)
    if os.path.lexists(target):
        raise FxtError(
            f"init: {target} exists; fxtgen init writes a new folder and never "
            "replaces one (give another NAME or -o DIR)"
        )
    parent = target.resolve().parent
    if not parent.is_dir():
        raise FxtError(f"init: {parent} is not a folder")
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=parent))
    try:
        for rel, text in files.items():
            (tmp / rel).write_text(text, encoding="utf-8")
        os.rename(tmp, target)  # nothing half-written: the folder appears whole or not at all
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise FxtError(f"init: cannot write {target}: {err.strerror}") from None
    print(f"wrote {target}/ ({', '.join(files)})")
    print(
        f"next: cd {target} && fxtgen check {args.name}.yaml && make run (docs/getting-started.md)"
    )
    return 0
