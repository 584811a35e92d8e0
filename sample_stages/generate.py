"""Generate the sample stages into this folder (or --out DIR): the generator is
usd_retarget.samples (its docstring says how each character is made)."""

from __future__ import annotations

import pathlib
import sys

try:
    from usd_retarget.samples import main
except ImportError:  # run from a checkout that is not installed
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
    from usd_retarget.samples import main

if __name__ == "__main__":
    sys.exit(main(default_out=pathlib.Path(__file__).resolve().parent))
