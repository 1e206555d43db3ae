"""User-facing errors: the CLI prints ``str(err)`` of an :class:`FxtError` and exits 1."""

from __future__ import annotations

from fxtgen.model.problem import Where


class FxtError(Exception):
    """Base of every error meant for the user (printed without a traceback)."""


class SpecError(FxtError):
    """One or more mistakes in a spec, each at a place: ``file:line:col: key: message``."""

    def __init__(self, where: Where, message: str) -> None:
        self.problems: list[tuple[Where, str]] = [(where, message)]
        super().__init__(self._text())

    @classmethod
    def many(cls, problems: list[tuple[Where, str]]) -> SpecError:
        """One error reporting every problem of ``problems`` (one line each, in order)."""
        if not problems:
            raise ValueError("SpecError.many needs at least one problem")
        err = cls(*problems[0])
        err.problems = list(problems)
        err.args = (err._text(),)
        return err

    @property
    def where(self) -> Where:
        """Place of the first problem."""
        return self.problems[0][0]

    @property
    def message(self) -> str:
        """Message of the first problem (without its place)."""
        return self.problems[0][1]

    def _text(self) -> str:
        return "\n".join(f"{w}: {m}" for w, m in self.problems)

    def __str__(self) -> str:
        return self._text()
