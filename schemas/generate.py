"""Regenerate the codeless usdRetarget schema files shipped inside the package.

    python schemas/generate.py          # write usd_retarget/plugin/usdRetarget/*
    python schemas/generate.py --check  # exit 1 if the shipped copies are stale

Runs usd-core's own generator (``python -m pxr.Usd.usdGenSchema``, which needs
jinja2), then fills the plugInfo.json placeholders for a codeless, resource-only
plugin whose files sit side by side.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
SOURCE = HERE / "schema.usda"
SHIPPED = HERE.parent / "usd_retarget" / "plugin" / "usdRetarget"
FILES = ("plugInfo.json", "generatedSchema.usda")
PLACEHOLDERS = {
    "@PLUG_INFO_LIBRARY_PATH@": "",
    "@PLUG_INFO_RESOURCE_PATH@": ".",
    "@PLUG_INFO_ROOT@": ".",
}


def generate() -> dict[str, str]:
    """Run usdGenSchema on schema.usda and return {file name: text}."""
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "pxr.Usd.usdGenSchema", str(SOURCE), tmp],
                       check=True, cwd=tmp, capture_output=True, text=True)
        out = {}
        for name in FILES:
            text = (pathlib.Path(tmp) / name).read_text()
            for key, value in PLACEHOLDERS.items():
                text = text.replace(key, value)
            out[name] = text
        return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args(argv)
    files = generate()
    if args.check:
        stale = [n for n, t in files.items()
                 if not (SHIPPED / n).exists() or (SHIPPED / n).read_text() != t]
        for name in stale:
            print(f"stale: {SHIPPED / name}", file=sys.stderr)
        return 1 if stale else 0
    SHIPPED.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (SHIPPED / name).write_text(text)
        print(f"wrote {SHIPPED / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
