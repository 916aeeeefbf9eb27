"""Open any supported dataset folder with the right reader, detected from the folder's layout."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from ..errors import DataError
from .euroc import EurocOptions, EurocSequence
from .sequence import Sequence
from .tartanair import TartanAirOptions, TartanAirSequence
from .tum_rgbd import TumRgbdOptions, TumRgbdSequence

KNOWN_FORMATS = {
    "euroc": "EuRoC ASL (a mav0/ folder, or the mav0 folder itself)",
    "tartanair": "TartanAir (image_left/ and pose_left.txt)",
    "tum": "TUM RGB-D / ETH3D SLAM (rgb.txt)",
}
"""Format name -> how it is recognised; the order is the detection order."""


def detect_format(path: str | Path) -> str:
    """The format of dataset folder ``path``: ``euroc``, ``tartanair`` or ``tum``; DataError if none fits."""
    path = Path(path)
    if not path.is_dir():
        raise DataError("not a folder (a dataset is opened by its folder)", path)
    if path.name == "mav0" or (path / "mav0").is_dir():
        return "euroc"
    if (path / "image_left").is_dir() and (path / "pose_left.txt").is_file():
        return "tartanair"
    if (path / "rgb.txt").is_file():
        return "tum"
    known = "; ".join(KNOWN_FORMATS.values())
    raise DataError(f"unrecognised dataset layout; known formats: {known}", path)


def _options(cls, fmt: str, **kw):
    """Build options dataclass ``cls`` from ``kw``; an option the format lacks is a TypeError naming it."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(kw) - names)
    if unknown:
        raise TypeError(f"{fmt} sequences take no option(s) {', '.join(unknown)}; "
                        f"they accept {', '.join(sorted(names))}")
    return cls(**kw)


def open_sequence(path: str | Path, stereo: bool = True, resolution: tuple[int, int] | None = None,
                  **kw) -> Sequence:
    """Open the dataset folder ``path`` with the reader for its detected format.

    Args:
        path: dataset folder (see :data:`KNOWN_FORMATS` for how each format is recognised).
        stereo: deliver both cameras where the format has a stereo pair (ignored for TUM RGB-D, which is mono).
        resolution: ``(width, height)`` to resize images to (intrinsics scaled), or None to keep the size.
        **kw: further fields of the format's options dataclass (e.g. ``undistort`` for EuRoC, ``rate_hz`` for
            TartanAir, ``max_dt`` / ``require_depth`` for TUM); one the format does not have is a TypeError.
    """
    fmt = detect_format(path)
    if fmt == "euroc":
        return EurocSequence(path, _options(EurocOptions, fmt, stereo=stereo, resolution=resolution, **kw))
    if fmt == "tartanair":
        return TartanAirSequence(path, _options(TartanAirOptions, fmt, stereo=stereo, resolution=resolution, **kw))
    return TumRgbdSequence(path, _options(TumRgbdOptions, fmt, resolution=resolution, **kw))
