"""CSV logs with one row per training step (``log.csv``, ``val.csv``): atomic rewrites, and truncation back
to a checkpoint's step when a run resumes (the rows after it are produced again)."""

from __future__ import annotations

import csv
import os
from pathlib import Path


def read_rows(path: Path) -> tuple[list[dict], tuple[str, ...]]:
    """(rows, column names) of a CSV log; ([], ()) when the file does not exist."""
    if not path.is_file():
        return [], ()
    with open(path) as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        return rows, tuple(reader.fieldnames or ())


def write_rows(path: Path, rows: list[dict], fields: tuple[str, ...]) -> None:
    """Replace ``path`` by a CSV of ``rows`` with columns ``fields`` (extra keys ignored), atomically."""
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        wr.writeheader()
        wr.writerows(rows)
    os.replace(tmp, path)


def truncate_rows(path: Path, step: int, fields: tuple[str, ...]) -> int:
    """Drop the rows after ``step`` (column ``step``); rewrite with columns ``fields`` when rows were dropped or
    the file has other columns (an older log). Returns the number of rows dropped (0 without a file)."""
    rows, header = read_rows(path)
    kept = [r for r in rows if int(r["step"]) <= step]
    if path.is_file() and (len(kept) != len(rows) or header != fields):
        write_rows(path, kept, fields)
    return len(rows) - len(kept)


def append_row(path: Path, row: dict, fields: tuple[str, ...]) -> None:
    """Append one row to the CSV ``path`` (with the header when the file is new or empty), opening and
    closing it each time: a log replaced under a running job (a checkout, a ``git stash``) gets the later
    rows instead of an unlinked file taking them."""
    new = not path.is_file() or path.stat().st_size == 0
    with open(path, "a", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        if new:
            wr.writeheader()
        wr.writerow(row)
