"""``--resolution WxH`` of the command line: parsing, checking and printing image sizes (width, height)."""

from __future__ import annotations

import argparse

NATIVE = "native"
"""``--resolution native`` of the processes: the recording's own image size (None in code)."""


def parse_resolution(s: str) -> tuple[int, int]:
    """``WxH`` -> (width, height), both positive: an argparse ``type`` (usage error otherwise)."""
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 376x240 (got {s!r})") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"resolution must be positive (got {s})")
    return w, h


def parse_resolution_or_native(s: str) -> tuple[int, int] | None:
    """As :func:`parse_resolution`, and ``native`` -> None (keep the recording's size)."""
    return None if s.lower() == NATIVE else parse_resolution(s)


def resolution_text(resolution: tuple[int, int] | None) -> str:
    """``WxH`` (or ``native`` for None): the form ``--resolution`` takes and ``metrics.json`` records."""
    return NATIVE if resolution is None else f"{resolution[0]}x{resolution[1]}"


def stride_error(size: tuple[int, int], stride: int) -> str | None:
    """Why (width, height) ``size`` cannot be a network input of ``stride`` (both sides must be multiples of
    it), or None when it can."""
    if size[0] % stride or size[1] % stride:
        return f"--resolution must be a multiple of {stride} in both sides (got {resolution_text(size)})"
    return None
