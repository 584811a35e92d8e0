"""Project exceptions: every message names the file, the prim and what is wrong."""

from __future__ import annotations


class RetargetError(Exception):
    """Base class for every error usd-retarget raises on bad input or output."""

    def __init__(self, what: str, path: str | None = None, prim: str | None = None, *, detail: str | None = None):
        self.what = what
        self.detail = detail          # the underlying library's own text (USD's), for --verbose
        self.path = None if path is None else str(path)
        self.prim = None if prim is None else str(prim)
        parts = [p for p in (self.path, self.prim) if p]
        super().__init__(": ".join(parts + [what]))


class StageError(RetargetError):
    """A stage cannot be opened, or has no usable mesh."""


class TopologyError(StageError):
    """Face lists are malformed or change over time."""


class MarkerError(RetargetError):
    """Marker pairs are malformed, out of range or too few."""


class SegmentationError(RetargetError):
    """A segmentation cannot be made or an authored one is invalid."""


class OutputError(RetargetError):
    """An output cannot be written (exists, would overwrite an input, ...)."""


class OptionError(RetargetError):
    """An option value the run cannot use (e.g. speed factors that exclude the goal's own speeds)."""
