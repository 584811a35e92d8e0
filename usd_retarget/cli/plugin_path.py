"""Print the folder to put on PXR_PLUGINPATH_NAME so usdview and usdcat see the usdRetarget schema.

    export PXR_PLUGINPATH_NAME="$(usd-retarget plugin-path)${PXR_PLUGINPATH_NAME:+:$PXR_PLUGINPATH_NAME}"
"""

from __future__ import annotations

from ..usd import schema


def add_args(parser) -> None:
    pass


def run(args) -> int:
    print(schema.plugin_path())
    return 0
