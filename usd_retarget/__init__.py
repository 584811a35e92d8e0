"""usd-retarget: retarget mesh animation between USD characters and make it physically plausible."""

from __future__ import annotations

__version__ = "0.1.0"
TOOL_NAME = "usd-retarget"

from . import schema as _schema  # noqa: E402  (registers the plugin before any stage opens)

_schema.register()
