"""Files: atomic writes (temporary file beside the target, then rename) and JSON reports."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile

import numpy as np


def temporary_beside(final: str, suffix: str | None = None) -> str:
    """A new, empty temporary file beside `final` (same folder, so a rename is atomic and
    relative paths from it resolve as from `final`), ending in `suffix` (default: final's
    extension, so USD picks the same file format)."""
    suffix = suffix if suffix is not None else os.path.splitext(final)[1]
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(final) + ".", suffix=".tmp" + suffix,
                               dir=os.path.dirname(final) or ".")
    os.close(fd)
    return tmp


def commit(tmp: str, final: str) -> None:
    """Rename a finished temporary file over `final`, with the permissions an ordinary open()
    would give (0666 less the umask), not mkstemp's private 0600, so pipeline outputs stay
    readable by the rest of the team."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, final)


def discard(tmp: str) -> None:
    """Remove a temporary file if it is still there."""
    if os.path.exists(tmp):
        os.unlink(tmp)


@contextlib.contextmanager
def atomic_path(final: str, suffix: str | None = None):
    """Yield a temporary path beside `final`; rename it over `final` only if the block succeeds."""
    tmp = temporary_beside(final, suffix)
    try:
        yield tmp
        commit(tmp, final)
    finally:
        discard(tmp)


def write_text_atomic(path: str, text: str) -> None:
    with atomic_path(os.path.abspath(path)) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)


def write_json_atomic(path: str, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
