"""User-facing errors: one line naming the file and the problem, exit status 2."""

from __future__ import annotations

from pathlib import Path


class MgslamError(Exception):
    """An error caused by the user's input; the CLI prints it as one line and exits with 2."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(f"{where}{message}")
