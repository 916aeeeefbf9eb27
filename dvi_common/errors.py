"""Error types for bad input.

Every reader raises :class:`DataError` with the offending file (and line where there is one), so a user
sees exactly what to fix instead of a stack trace from deep inside numpy or OpenCV.
"""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Malformed, missing or inconsistent input data.

    Attributes:
        path: the file (or folder) at fault.
        line: 1-based line number in ``path`` where the problem is, or ``None``.
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
