"""Reading numeric text tables (CSV / whitespace) with line-accurate errors and timestamp checks.

Policy for timestamps, shared by every reader:
- a row whose timestamp equals the previous one is a duplicate: it is dropped and a warning logged;
- a timestamp smaller than the previous one is an error naming the file and line (we never guess an order);
- NaN / non-numeric fields are errors naming the file and line.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError

log = logging.getLogger(__name__)

STAMP_EPS_S = 1e-6
"""Slack when comparing float-second time spans: 10 frames at 20 Hz must count as 0.5 s."""


@dataclass
class Table:
    """Rows of a numeric table: ``values`` (N,C) float64, ``first`` (N,) the first column kept as raw text
    (exact integer nanoseconds for EuRoC), ``extra`` (N,) remaining text columns when ``text_cols`` > 0,
    ``lines`` (N,) 1-based source line numbers."""

    path: Path
    values: np.ndarray
    first: list[str]
    extra: list[list[str]]
    lines: np.ndarray


def read_table(path: str | Path, n_numeric: int | None = None, text_cols: int = 0,
               sep: str | None = None) -> Table:
    """Read a table, skipping blank lines and ``#`` comments.

    Args:
        path: file to read.
        n_numeric: number of numeric columns expected (all columns if None); fewer is an error.
        text_cols: number of trailing text columns (e.g. file names) after the numeric ones.
        sep: ``","`` for CSV, None for whitespace.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("file not found", path)
    rows, first, extra, lines = [], [], [], []
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.strip()
            if not s or s.startswith("#") or s.startswith("%"):
                continue
            parts = [p.strip() for p in (s.split(sep) if sep else s.split())]
            parts = [p for p in parts if p != ""] if sep is None else parts
            need = (n_numeric if n_numeric is not None else len(parts) - text_cols) + text_cols
            if len(parts) < need:
                raise DataError(f"expected {need} columns, found {len(parts)}", path, lineno)
            num = parts[: need - text_cols]
            if n_numeric is None and rows and len(num) != len(rows[0]):
                raise DataError(f"expected {len(rows[0]) + text_cols} columns (as on line {lines[0]}), "
                                f"found {len(parts)}", path, lineno)
            try:
                vals = [float(p) for p in num]
            except ValueError:
                raise DataError(f"non-numeric field in {num!r}", path, lineno) from None
            if not np.all(np.isfinite(vals)):
                raise DataError("NaN or infinite value", path, lineno)
            rows.append(vals)
            first.append(num[0])
            extra.append(parts[need - text_cols: need])
            lines.append(lineno)
    if not rows:
        raise DataError("no data rows", path)
    ncol = {len(r) for r in rows}
    if len(ncol) != 1:
        raise DataError("rows have different numbers of columns", path)
    return Table(path, np.asarray(rows, dtype=np.float64), first, extra, np.asarray(lines))


def check_increasing(t: np.ndarray, path: Path, lines: np.ndarray, what: str = "timestamp") -> np.ndarray:
    """Validate timestamps ``t`` (N,) and return the boolean mask of rows to keep.

    Duplicates (equal to the previous kept stamp) are dropped with a warning; a decrease raises DataError.
    """
    keep = np.ones(len(t), dtype=bool)
    dup = 0
    last = -np.inf
    for i, ti in enumerate(t):
        if ti == last:
            keep[i] = False
            dup += 1
            continue
        if ti < last:
            raise DataError(f"{what} {ti!r} is earlier than the previous row's; rows must be time-ordered",
                            path, int(lines[i]))
        last = ti
    if dup:
        log.warning("%s: dropped %d row(s) with duplicate %s (kept the first of each)", path, dup, what)
    return keep


def ns_to_s(stamps: list[str], path: Path, lines: np.ndarray) -> np.ndarray:
    """Integer-nanosecond strings -> float64 seconds, exact to the nanosecond before the division."""
    out = np.empty(len(stamps))
    for i, s in enumerate(stamps):
        try:
            out[i] = int(s) / 10**9  # exact integer division rounds once
        except ValueError:
            try:
                out[i] = float(s) * 1e-9
            except ValueError:
                raise DataError(f"bad nanosecond timestamp {s!r}", path, int(lines[i])) from None
    return out


def find_gaps(t: np.ndarray, rate_hz: float, factor: float = 2.5) -> list[tuple[float, float]]:
    """Intervals where consecutive samples are more than ``factor`` nominal periods apart."""
    if len(t) < 2 or rate_hz <= 0:
        return []
    dt = np.diff(t)
    idx = np.nonzero(dt > factor / rate_hz)[0]
    return [(float(t[i]), float(t[i + 1])) for i in idx]
