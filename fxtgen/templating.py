"""The jinja2 templates of the generated files, wherever fxtgen runs from.

The project keeps them in ``templates/`` at its root; the build maps that folder onto the
package ``fxtgen.templates`` (``package-dir`` in pyproject.toml), so a wheel, an sdist install
and the editable install all find them with :mod:`importlib.resources`. A bare checkout on
``sys.path`` (no install at all) falls back to ``templates/`` beside the package.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import jinja2

from fxtgen.model.status import CODES

if TYPE_CHECKING:
    from importlib.abc import Traversable


def template_root() -> Traversable:
    """The folder holding controller.c.j2 and the others (pil/ below it)."""
    try:
        return resources.files("fxtgen.templates")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parent.parent / "templates"


class ResourceLoader(jinja2.BaseLoader):
    """Templates read through a :class:`~importlib.abc.Traversable` (a zip works too)."""

    def __init__(self, root: Traversable):
        self.root = root

    def get_source(self, environment: jinja2.Environment, template: str):
        node = self.root
        for part in template.split("/"):
            node = node.joinpath(part)
        if not node.is_file():
            raise jinja2.TemplateNotFound(template)
        return node.read_text(encoding="utf-8"), None, lambda: True


def environment(subdir: str = "") -> jinja2.Environment:
    """The strict environment every template is rendered with (``subdir``: e.g. ``pil``); every
    template reads the status codes as ``status`` (:data:`fxtgen.model.status.CODES`)."""
    root = template_root()
    env = jinja2.Environment(
        loader=ResourceLoader(root.joinpath(subdir) if subdir else root),
        keep_trailing_newline=True,
        undefined=jinja2.StrictUndefined,
    )
    env.globals["status"] = CODES
    return env
